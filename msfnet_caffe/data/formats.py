"""Readers and writers of the stereo file formats: PFM, KITTI's 16-bit disparity PNG, 8-bit label PNGs, colour
images and sample list files.

Every reader raises :class:`DataError` (a ValueError whose text starts with the file's path) for a missing,
unreadable, truncated or malformed file; every writer writes atomically (a temporary file in the same folder,
then ``os.replace``), so a reader never sees half a file.

- PFM (``read_pfm`` / ``write_pfm``): the header ``Pf`` (1 channel) or ``PF`` (3 channels), then ``width
  height``, then a scale whose sign gives the byte order (negative: little-endian, positive: big-endian; its
  magnitude is not applied, as Scene Flow's own reader does not), separated by whitespace and ended by one
  whitespace byte; then float32 rows stored bottom to top. The reader returns rows top to bottom.
- KITTI disparity PNG: uint16, disparity = value / 256, 0 = no ground truth (returned as NaN).
- Images: PNG or JPEG (any format OpenCV decodes is accepted; the truncation check is made for PNG and JPEG),
  colour or grey, returned as float32 (H, W, 3) in **BGR** order with values 0..255 (OpenCV's and Caffe's
  habit; the DispNet fork's data layers read with OpenCV too).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from msfnet_caffe.files.atomic import write_atomically
from msfnet_caffe.errors import FileError

__all__ = ["DataError", "read_image", "read_kitti_disparity", "read_label_png", "read_list_file", "read_pfm",
           "write_image", "write_kitti_disparity", "write_label_png", "write_list_file", "write_pfm"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_JPEG_SOI, _JPEG_EOI = b"\xff\xd8\xff", b"\xff\xd9"
# magic, width, height, scale, then exactly one whitespace byte before the pixel data.
_PFM_HEADER = re.compile(rb"\A(P[Ff])\s+(\d+)\s+(\d+)\s+(\S+)\s")
_PFM_HEADER_MAX = 256


class DataError(FileError):
    """A data file that cannot be used: the message is ``path: reason`` (a :class:`~msfnet_caffe.errors.FileError`
    and a ValueError; picklable, so that it can travel from a loader worker)."""


def _read_bytes(path: str | os.PathLike) -> bytes:
    try:
        with open(path, "rb") as file:
            return file.read()
    except FileNotFoundError:
        raise DataError(path, "no such file") from None
    except IsADirectoryError:
        raise DataError(path, "is a directory, not a file") from None
    except OSError as error:
        raise DataError(path, f"cannot be read ({error.strerror or error})") from None


# --- PFM ----------------------------------------------------------------------------------------------------

def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """A PFM file as float32, rows top to bottom: (H, W) for ``Pf``, (H, W, 3) for ``PF``."""
    data = _read_bytes(path)
    match = _PFM_HEADER.match(data[:_PFM_HEADER_MAX])
    if match is None:
        start = data[:2]
        if start not in (b"PF", b"Pf"):
            raise DataError(path, f"not a PFM file: starts with {start!r}, expected b'PF' or b'Pf'")
        raise DataError(path, "malformed PFM header: expected 'PF|Pf <width> <height> <scale>' then one "
                              f"whitespace byte, got {data[:40]!r}")
    magic, width, height, scale_text = match.groups()
    width, height = int(width), int(height)
    try:
        scale = float(scale_text)
    except ValueError:
        raise DataError(path, f"PFM scale {scale_text.decode(errors='replace')!r} is not a number") from None
    if width <= 0 or height <= 0:
        raise DataError(path, f"PFM size {width}x{height} is empty")
    if scale == 0 or not np.isfinite(scale):
        raise DataError(path, f"PFM scale {scale} gives no byte order (negative: little-endian, positive: big)")
    channels = 3 if magic == b"PF" else 1
    expected = width * height * channels * 4
    pixels = len(data) - match.end()
    if pixels != expected:
        what = "truncated" if pixels < expected else "has trailing bytes"
        raise DataError(path, f"{what}: {pixels} bytes of pixel data for {width}x{height}x{channels} float32 "
                              f"({expected} bytes)")
    array = np.frombuffer(data, dtype="<f4" if scale < 0 else ">f4", count=width * height * channels,
                          offset=match.end())
    array = array.reshape((height, width, channels) if channels == 3 else (height, width))
    return np.ascontiguousarray(array[::-1], dtype=np.float32)


def write_pfm(path: str | os.PathLike, array: np.ndarray) -> None:
    """Writes (H, W) or (H, W, 1) as ``Pf``, (H, W, 3) as ``PF``: little-endian (scale -1), rows bottom to top."""
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3) or 0 in array.shape:
        raise ValueError(f"write_pfm({path}): the array must be (H, W), (H, W, 1) or (H, W, 3), got shape "
                         f"{array.shape}")
    height, width = array.shape[:2]
    header = f"{'PF' if array.ndim == 3 else 'Pf'}\n{width} {height}\n-1.0\n".encode()
    write_atomically(path, header + np.ascontiguousarray(array[::-1], dtype="<f4").tobytes(), parents=True)


# --- PNG / JPEG ---------------------------------------------------------------------------------------------

def _check_complete(path: str | os.PathLike, data: bytes) -> None:
    """PNG must end with its IEND chunk, JPEG with its EOI marker (trailing zero padding allowed): OpenCV
    decodes a truncated file into a partly grey image without an error."""
    if data.startswith(_PNG_SIGNATURE) and not data.endswith(_PNG_IEND):
        raise DataError(path, f"truncated PNG ({len(data)} bytes, no IEND chunk at the end)")
    if data.startswith(_JPEG_SOI) and not data.rstrip(b"\x00").endswith(_JPEG_EOI):
        raise DataError(path, f"truncated JPEG ({len(data)} bytes, no end-of-image marker)")


def _decode(path: str | os.PathLike, flags: int) -> np.ndarray:
    data = _read_bytes(path)
    if not data:
        raise DataError(path, "is empty")
    _check_complete(path, data)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if image is None:
        raise DataError(path, "cannot be decoded as an image (corrupt, or a format OpenCV does not read)")
    return image


def read_image(path: str | os.PathLike) -> np.ndarray:
    """A colour or grey image as float32 (H, W, 3), BGR, values 0..255 (grey is repeated in the 3 channels, an
    alpha channel dropped, 16-bit images reduced to 8 bits as OpenCV's IMREAD_COLOR does)."""
    return _decode(path, cv2.IMREAD_COLOR).astype(np.float32)


def read_kitti_disparity(path: str | os.PathLike) -> np.ndarray:
    """KITTI's disparity PNG as float32 (H, W): uint16 value / 256, NaN where the value is 0 (no ground truth)."""
    raw = _decode(path, cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        channels = 1 if raw.ndim == 2 else raw.shape[2]
        raise DataError(path, f"a KITTI disparity map is a 1-channel uint16 PNG, this one is {channels}-channel "
                              f"{raw.dtype}")
    disparity = raw.astype(np.float32) / np.float32(256)
    disparity[raw == 0] = np.nan
    return disparity


def read_label_png(path: str | os.PathLike) -> np.ndarray:
    """A 1-channel 8- or 16-bit label PNG (KITTI's obj_map, the synthetic set's occlusion and object maps) as
    its integer array (H, W)."""
    raw = _decode(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        channels = 1 if raw.ndim == 2 else raw.shape[2]
        raise DataError(path, f"a label map is a 1-channel 8- or 16-bit PNG, this one is {channels}-channel "
                              f"{raw.dtype}")
    return raw


def _encode_png(path: str | os.PathLike, array: np.ndarray) -> bytes:
    ok, encoded = cv2.imencode(".png", array)
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode an array of shape {array.shape} ({array.dtype}) as PNG")
    return encoded.tobytes()


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Writes a uint8 image ((H, W) grey or (H, W, 3) BGR) as PNG (by the suffix: ``.png``) or JPEG, atomically."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"write_image({path}): expected uint8 (H, W) or (H, W, 3), got {image.dtype} "
                         f"{image.shape}")
    suffix = Path(path).suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"write_image({path}): the suffix must be .png, .jpg or .jpeg")
    ok, encoded = cv2.imencode(suffix, image)
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode the image")
    write_atomically(path, encoded.tobytes(), parents=True)


def write_kitti_disparity(path: str | os.PathLike, disparity: np.ndarray) -> None:
    """Writes (H, W) disparity as KITTI's uint16 PNG: round(d · 256), NaN (and d ≤ 0) as 0 = invalid, values
    clipped to 65535 (255.996 px)."""
    disparity = np.asarray(disparity, dtype=np.float64)
    if disparity.ndim != 2:
        raise ValueError(f"write_kitti_disparity({path}): expected (H, W), got shape {disparity.shape}")
    scaled = np.nan_to_num(np.rint(disparity * 256), nan=0.0, posinf=65535, neginf=0.0)
    raw = np.clip(scaled, 0, 65535).astype(np.uint16)
    raw[(disparity > 0) & (raw == 0)] = 1  # a valid disparity below 1/512 px must not read back as invalid
    write_atomically(path, _encode_png(path, raw), parents=True)


def write_label_png(path: str | os.PathLike, labels: np.ndarray) -> None:
    """Writes a (H, W) uint8 or uint16 label map as a 1-channel PNG, atomically."""
    labels = np.asarray(labels)
    if labels.ndim != 2 or labels.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"write_label_png({path}): expected uint8/uint16 (H, W), got {labels.dtype} "
                         f"{labels.shape}")
    write_atomically(path, _encode_png(path, labels), parents=True)


# --- list files ---------------------------------------------------------------------------------------------

def read_list_file(path: str | os.PathLike) -> list[tuple[str, int]]:
    """The sample ids of a list file with their 1-based line numbers: one id per line, surrounding whitespace
    ignored, blank lines and lines starting with ``#`` skipped."""
    data = _read_bytes(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise DataError(path, f"is not UTF-8 text (byte {error.start})") from None
    entries = []
    for number, line in enumerate(text.splitlines(), start=1):
        entry = line.strip()
        if entry and not entry.startswith("#"):
            entries.append((entry, number))
    return entries


def write_list_file(path: str | os.PathLike, ids: list[str], header: list[str] = ()) -> None:
    """Writes a list file: ``header`` lines as ``# ...`` comments, then one id per line, atomically."""
    lines = [f"# {line}".rstrip() for line in header] + list(ids)
    write_atomically(path, ("\n".join(lines) + "\n").encode("utf-8"), parents=True)
