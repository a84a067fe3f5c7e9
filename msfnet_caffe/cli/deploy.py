"""Running a deploy template as the DispNet/FlowNet Caffe fork's demo script runs one (``msfnet-caffe deploy``).

The fork ships its trained stereo networks as ``deploy.tpl.prototxt``: a net whose ``ImageData`` layers read the
list files ``tmp/img1.txt`` (left images) and ``tmp/img2.txt`` (right images), with ``$VARIABLES`` for the sizes
that depend on the images, and a ``PFMWriter`` that writes the result. Its demo script (DispNetCorr1D's
``demo.py``) measures the first image, fills the variables, writes the two lists and the filled
``tmp/deploy.prototxt``, and runs ``caffe test -model tmp/deploy.prototxt -weights W -iterations <pairs>``.
:func:`run_deploy` does the same:

- the images: one left and one right image, or two list files (names ending in ``.txt``, one image per line,
  empty lines skipped) of equal length; every image must exist and all must have the first one's size;
- the variables (:func:`template_values`), for width W and height H of the images, as one of two scripts
  (:data:`SCRIPTS`) fills them. ``dispnet``, the DispNet fork's demo (the default): sizes rounded up to
  multiples of 64, ``$TARGET_WIDTH`` W, ``$TARGET_HEIGHT`` H, ``$ADAPTED_WIDTH`` ⌈W / 64⌉ · 64,
  ``$ADAPTED_HEIGHT`` ⌈H / 64⌉ · 64, ``$SCALE_WIDTH`` W / ADAPTED_WIDTH with 8 decimals; and ``$SCALE_HEIGHT``
  H / ADAPTED_HEIGHT (FlowNet 2's script; DispNetCorr1D's template does not use it). ``iresnet-rob``, iResNet's
  ``models/test_rob.py`` (for ``deploy_iResNet_ROB.tpl.prototxt``): the adapted size enlarged first,
  ⌈1.4 W / 64⌉ · 64 by ⌈1.5 H / 64⌉ · 64, and where that exceeds 1034496 pixels scaled by
  s = √(1034496 / size): the width to ⌊s · AW / 64⌋ · 64 and the height to ⌈s · AH / 64⌉ · 64, or ⌊…⌋ where the
  ceiling would still exceed it; ``$SCALE_WIDTH`` W / ADAPTED_WIDTH; ``$TARGET_FOLDER`` ``.`` (the output
  folder) and ``$METHOD_NAME`` ``disp0iResNet_ROB`` (the script's Middlebury name; ``$METHOD_NAME_MIRROR`` with
  ``_s``); and iResNet's Caffe's PFMWriter, which names a batch of one ``folder/prefix suffix.pfm`` without the
  pass number, so one pair per run (as the script runs its images one by one). ``values`` sets any variable as given (``--set NAME=VALUE``), for those no script fills (iResNet's
  ``deploy_iresnet.tpl.prototxt`` has a ``$IMG_NUM`` that no released script sets) or to override one. Each is
  replaced as text wherever it occurs (the scripts' ``str.replace``); a ``$NAME`` left over is one error at
  its ``file:line:column``;
- the lists are written to ``tmp/img1.txt`` / ``tmp/img2.txt`` in a temporary folder (absolute image paths,
  one per line, as the script writes them) and the filled template next to them as ``tmp/deploy.prototxt``;
  a relative ``image_data_param.source`` is read from that folder (the script runs Caffe from the folder that
  holds ``tmp/``); a relative ``writer_param.folder`` (or ``file``) is taken under the output folder;
- layers without a name (the fork's templates leave their Silence layers unnamed) are built as they are: the
  Net accepts them as Caffe does;
- the net is built in the TEST phase, the weights are copied by layer name (``Net::CopyTrainedLayersFrom``,
  :func:`~msfnet_caffe.net_io.copy_from`), and it runs one forward pass per pair, pass i with the net's
  iteration i (``caffe test``'s ``set_iter``), which numbers the PFMWriter's files.

:func:`input_fed_net` turns a template into a plain deploy net (Input layers instead of ImageData, the
PFMWriter's bottom, negated as the writer negates it, as the output ``pfm_disp``), so that ``msfnet-caffe test`` and
``infer`` can score and run a template's model like the project's own deploy nets.
"""
from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import torch

import msfnet_caffe.layers  # noqa: F401  (registers the layer types, whose classes say what each reads and writes)
from msfnet_caffe.errors import LocatedError, MissingFileError, UsageError, require_file
from msfnet_caffe.layers.registry import registered_class
from msfnet_caffe.proto import Location, Message, parse

__all__ = ["DIVISOR", "DeployResult", "LIST_FILES", "SCRIPTS", "dispnetc_template", "fill_template", "image_size",
           "input_fed_net", "iresnet_rob_values", "run_deploy", "template_values"]

DIVISOR = 64
# The list files the fork's templates read: left images, right images.
LIST_FILES = ("tmp/img1.txt", "tmp/img2.txt")
_VARIABLE = re.compile(r"\$[A-Za-z_][A-Za-z0-9_]*")


def dispnet_values(width: int, height: int) -> dict[str, str]:
    """The DispNet fork's demo script's replacements for images of ``width`` × ``height``, as the text it writes."""
    adapted_width = math.ceil(width / DIVISOR) * DIVISOR
    adapted_height = math.ceil(height / DIVISOR) * DIVISOR
    return {**_size_values(width, height, adapted_width, adapted_height),
            "$SCALE_HEIGHT": "%.8f" % (height / adapted_height)}


def _size_values(width: int, height: int, adapted_width: int, adapted_height: int) -> dict[str, str]:
    """The size variables both scripts write, as the text they write."""
    return {
        "$ADAPTED_WIDTH": "%d" % adapted_width,
        "$ADAPTED_HEIGHT": "%d" % adapted_height,
        "$TARGET_WIDTH": "%d" % width,
        "$TARGET_HEIGHT": "%d" % height,
        "$SCALE_WIDTH": "%.8f" % (width / adapted_width),
    }


# iResNet's test_rob.py: the enlarged size and its limit.
IRESNET_W_FACTOR, IRESNET_H_FACTOR, IRESNET_MAX_SIZE = 1.4, 1.5, 1034496.0
IRESNET_METHOD = "iResNet_ROB"


def iresnet_rob_values(width: int, height: int) -> dict[str, str]:
    """iResNet's ``test_rob.py`` replacements for images of ``width`` × ``height`` (see the module docstring), in
    its arithmetic (Python 2 floats from ``ceil`` / ``floor``; ``'%d'`` of them)."""
    adapted_width = math.ceil(IRESNET_W_FACTOR * width / DIVISOR) * DIVISOR
    adapted_height = math.ceil(IRESNET_H_FACTOR * height / DIVISOR) * DIVISOR
    adapted_size = adapted_width * adapted_height
    if adapted_size > IRESNET_MAX_SIZE:
        scaling = (IRESNET_MAX_SIZE / adapted_size) ** 0.5
        adapted_width = math.floor(scaling * adapted_width / DIVISOR) * DIVISOR
        height_up = math.ceil(scaling * adapted_height / DIVISOR) * DIVISOR
        if adapted_width * height_up > IRESNET_MAX_SIZE:
            adapted_height = math.floor(scaling * adapted_height / DIVISOR) * DIVISOR
        else:
            adapted_height = height_up
    name = "disp0" + IRESNET_METHOD
    return {
        **_size_values(width, height, adapted_width, adapted_height),
        "$TARGET_FOLDER": ".",
        "$METHOD_NAME": name,
        "$METHOD_NAME_MIRROR": name + "_s",
    }


# --script name -> the replacements of the script that fills a template of that family.
SCRIPTS = {"dispnet": dispnet_values, "iresnet-rob": iresnet_rob_values}


def template_values(width: int, height: int, script: str = "dispnet",
                    values: dict[str, str] | None = None) -> dict[str, str]:
    """The replacements of ``script`` (:data:`SCRIPTS`) for images of ``width`` × ``height``, with ``values``
    ({NAME: text}, NAME with or without its ``$``) set on top."""
    if script not in SCRIPTS:
        raise UsageError(f"--script: unknown script {script!r} (known: {', '.join(SCRIPTS)})")
    filled = SCRIPTS[script](width, height)
    for name, text in (values or {}).items():
        key = name if name.startswith("$") else "$" + name
        if not _VARIABLE.fullmatch(key):
            raise UsageError(f"--set: {name!r} is not a variable name (letters, digits and _)")
        filled[key] = text
    return filled


def fill_template(text: str, values: dict[str, str], filename: str = "<template>") -> str:
    """``text`` with every variable of ``values`` replaced (plain text replacement, longest name first, so that
    no name eats the start of a longer one); a ``$NAME`` left outside a ``#`` comment is a LocatedError at its
    place in ``filename``."""
    for name in sorted(values, key=len, reverse=True):
        text = text.replace(name, values[name])
    for number, line in enumerate(text.split("\n"), start=1):
        code = line.split("#", 1)[0]
        match = _VARIABLE.search(code)
        if match:
            known = ", ".join(sorted(values))
            raise LocatedError(Location(filename, number, match.start() + 1),
                               f"template variable {match.group()} is not one the deploy command fills "
                               f"(it fills {known}): give it with --set {match.group()[1:]}=VALUE, or --script "
                               f"for another script's variables")
    return text


def image_size(path: str) -> tuple[int, int]:
    """(width, height) of an image file, as the fork's ``get_image_size`` tool prints it."""
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise UsageError(f"{path}: not an image OpenCV can read")
    return int(image.shape[1]), int(image.shape[0])


def _read_list(path: str) -> list[str]:
    with open(require_file(path, "image list")) as handle:
        return [line.strip() for line in handle if line.strip()]


def _pairs(left: str, right: str) -> tuple[list[tuple[str, str]], tuple[int, int]]:
    """The image pairs and their common (width, height), checked as the demo script checks them."""
    if left.lower().endswith(".txt"):
        lefts, rights = _read_list(left), _read_list(right)
        if len(lefts) != len(rights):
            raise UsageError(f"unequal numbers of images in the lists {left} ({len(lefts)}) and {right} "
                             f"({len(rights)})")
        if not lefts:
            raise UsageError(f"the image list {left} is empty")
    else:
        lefts, rights = [left], [right]
    size = None
    for a, b in zip(lefts, rights):
        for path in (a, b):
            if not os.path.isfile(path):
                raise MissingFileError(path, "image")
            this = image_size(path)
            if size is None:
                size = this
            elif this != size:
                raise UsageError(f"the images do not all have the same size: {path} is {this[0]} x {this[1]}, "
                                 f"{lefts[0]} is {size[0]} x {size[1]} (width x height)")
    return list(zip(lefts, rights)), size


def _layers_with_classes(message: Message) -> list[tuple[Message, type | None]]:
    """Each ``layer { ... }`` with its registered class (None for a type not implemented here: the Net's build
    reports it)."""
    return [(layer, registered_class(layer.get("type", ""))) for layer in message.get_all("layer")
            if isinstance(layer, Message)]


def _rebase(message: Message, read_base: str, written_base: str) -> None:
    """Makes the relative paths of the files the layers read relative to ``read_base``, of those they write
    relative to ``written_base`` (each layer class says which parameters name files)."""
    for layer, cls in _layers_with_classes(message):
        if cls is None:
            continue
        for paths, base in ((cls.read_paths, read_base), (cls.written_paths, written_base)):
            for param, names in paths.items():
                params = layer.get(param)
                if not isinstance(params, Message):
                    continue
                for name in names:
                    for item in params.get_fields(name):
                        if isinstance(item.value, str) and item.value and not os.path.isabs(item.value):
                            item.value = os.path.normpath(os.path.join(base, item.value))


def input_fed_net(template: str | os.PathLike, width: int, height: int, script: str = "dispnet",
                  values: dict[str, str] | None = None) -> str:
    """The template filled for ``width`` × ``height`` (as ``script`` fills it, ``values`` on top: see
    :func:`template_values`) as a deploy net that ``msfnet-caffe test`` / ``infer``
    feed: each ImageData layer becomes an Input layer of its first top (1 × C × height × width, C = 3, or 1
    with ``is_color: false``), in the same order (left first); the Silence layers that only swallowed the
    labels and the writer layers (PFMWriter, FloatWriter) are dropped, and a Power layer ``pfm_disp`` (scale -1)
    gives what the PFMWriter would write, its bottom negated, as the net's only output."""
    from msfnet_caffe.proto import from_dict, to_text

    template = require_file(template, "template")
    with open(template, encoding="utf-8") as handle:
        message = parse(fill_template(handle.read(), template_values(width, height, script, values), template),
                        template)
    labels, kept, written = set(), [], []
    for layer, cls in _layers_with_classes(message):
        replacement = cls.as_input_layer(layer, height, width) if cls is not None else None
        if replacement is not None:
            kept.append(replacement[0])
            labels.update(replacement[1])
        elif cls is not None and cls.discards_bottoms and set(layer.get_all("bottom")) <= labels:
            continue
        elif cls is not None and cls.written_paths:
            written.extend(layer.get_all("bottom"))
        else:
            kept.append(layer)
    if not written:
        raise UsageError(f"{template}: no writer layer (PFMWriter, FloatWriter) tells which blob is the result")
    kept.append(from_dict({"name": "pfm_disp", "type": "Power", "bottom": [written[0]], "top": ["pfm_disp"],
                           "power_param": {"scale": -1.0}}))
    net = Message(filename=template)
    if message.get("name"):
        net.add("name", message.get("name"))
    for layer in kept:
        net.add("layer", layer)
    header = (f"# {os.path.basename(template)} filled for {width} x {height}, fed by Input layers\n"
              f"# (msfnet-caffe deploy --input-net); the output pfm_disp is what its PFMWriter writes.\n")
    return header + to_text(net)


@dataclass
class DeployResult:
    """What :func:`run_deploy` did: the filled template's values, the pairs run, the files the PFMWriter
    layers wrote (in order) and the seconds the forward passes took."""

    values: dict[str, str]
    pairs: list[tuple[str, str]]
    written: list[str] = field(default_factory=list)
    seconds: float = 0.0


def run_deploy(template: str | os.PathLike, weights: str | os.PathLike | None, left: str, right: str,
               out_dir: str | os.PathLike, *, device: str | torch.device = "cpu", keep_filled: bool = True,
               on_pass=None, script: str = "dispnet", values: dict[str, str] | None = None) -> DeployResult:
    """Runs ``template`` on the pair (or lists) ``left`` / ``right`` as the fork's demo script does (module
    docstring), its variables filled as ``script`` fills them, with ``values`` on top; the PFMWriter's relative
    folder is under ``out_dir``, where the filled template is also kept as ``deploy.prototxt`` with
    ``keep_filled``. ``weights`` None runs the net as initialised (for timing). ``on_pass(i, n)`` is called
    after each forward pass."""
    import time

    from msfnet_caffe.runtime.memory import require_fits
    from msfnet_caffe.net import Net
    from msfnet_caffe.net_io import copy_from

    template = require_file(template, "template")
    if weights is not None:
        weights = require_file(weights, "weights")
    left, right = os.path.abspath(left), os.path.abspath(right)
    pairs, (width, height) = _pairs(left, right)
    if script == "iresnet-rob" and len(pairs) > 1:
        raise UsageError(f"--script iresnet-rob runs one pair ({len(pairs)} given): iResNet's PFMWriter names its "
                         f"file without the pass number, so every pair would overwrite the last (its test_rob.py "
                         f"runs each image pair on its own)")
    values = template_values(width, height, script, values)
    with open(template, encoding="utf-8") as handle:
        filled = fill_template(handle.read(), values, template)
    out_dir = os.path.abspath(os.fspath(out_dir))
    os.makedirs(out_dir, exist_ok=True)
    result = DeployResult(values, pairs)
    with tempfile.TemporaryDirectory(prefix="msfnet-deploy-") as work:
        os.makedirs(os.path.join(work, "tmp"))
        for index, list_file in enumerate(LIST_FILES):
            with open(os.path.join(work, list_file), "w") as handle:
                handle.writelines(f"{pair[index]}\n" for pair in pairs)
        Path(work, "tmp", "deploy.prototxt").write_text(filled)
        message = parse(filled, template)
        _rebase(message, work, out_dir)
        net = Net(message, "TEST")
        require_fits(net.memory_estimate().forward, f"the deploy net's forward at {width} x {height}",
                     "run it on smaller images, or where more memory is free", device)
        if weights is not None:
            copy_from(net, weights)
        net.to(device)
        net.eval()
        writers = [layer for layer in net.layers if layer.written_paths]
        if script == "iresnet-rob":
            for writer in writers:
                if writer.type_name == "PFMWriter":  # iResNet's Caffe changed this writer's names, not FloatWriter's
                    writer.number_single_items = False
        start = time.perf_counter()
        with torch.no_grad():
            for i in range(len(pairs)):
                for writer in writers:
                    writer.set_iter(i)
                net()
                for writer in writers:
                    result.written.extend(writer.written)
                if on_pass is not None:
                    on_pass(i, len(pairs))
        result.seconds = time.perf_counter() - start
        for layer in net.layers:
            close = getattr(layer, "close", None)
            if close is not None:
                close()
    if keep_filled:
        from msfnet_caffe.files.atomic import write_atomically
        write_atomically(os.path.join(out_dir, "deploy.prototxt"), filled.encode())
    return result


# --------------------------------------------------------------------------------------------- the DispNetC template

TEMPLATE_PATH = Path(__file__).resolve().parents[2] / "prototxt" / "dispnetc_deploy.tpl.prototxt"

_TEMPLATE_HEADER = """\
# DispNetC (msfnet_caffe/models.py) as a deploy template in the layout of the DispNet Caffe fork's
# deploy.tpl.prototxt, for `msfnet-caffe deploy --template prototxt/dispnetc_deploy.tpl.prototxt ...`.
# Generated by `python -m msfnet_caffe.cli.deploy` (msfnet_caffe/cli/deploy.py): edit that, not this file.
#
# In: two ImageData layers read the left / right images listed in tmp/img1.txt / tmp/img2.txt (BGR, 0..255);
# Power scales them to 0..1, DataAugmentation takes the whole image ($TARGET_WIDTH x $TARGET_HEIGHT) and
# subtracts 0.5 per channel (the 0.5 shift of the generated nets' own input Power layers), Resample brings
# them to the multiple of 64 above ($ADAPTED_WIDTH x $ADAPTED_HEIGHT).
# Out: disp is resampled to the image size and its values scaled by $SCALE_WIDTH (image width / adapted width);
# the scale is negated because PFMWriter writes the negated values (the fork's convention), so the PFM files
# hold positive disparities in pixels of the image.
name: "dispnetc"
"""

_TEMPLATE_INPUT = """\
layer {
  name: "Image1"
  type: "ImageData"
  top: "img0"
  top: "label0"
  image_data_param {
    source: "tmp/img1.txt"
    batch_size: 1
  }
}
layer {
  name: "Image2"
  type: "ImageData"
  top: "img1"
  top: "label1"
  image_data_param {
    source: "tmp/img2.txt"
    batch_size: 1
  }
}
layer {
  name: "silence_labels"
  type: "Silence"
  bottom: "label0"
  bottom: "label1"
}
{scale_and_augment}"""

_TEMPLATE_SIDE = """\
layer {
  name: "img{i}_scale"
  type: "Power"
  bottom: "img{i}"
  top: "img{i}s"
  power_param {
    scale: 0.00392156862745098
  }
}
layer {
  name: "img{i}s_aug"
  type: "DataAugmentation"
  bottom: "img{i}s"
  top: "img{i}_nomean"
  augmentation_param {
    augment_during_test: true
    mean_per_pixel: false
    mean: 0.5
    mean: 0.5
    mean: 0.5
    crop_width: $TARGET_WIDTH
    crop_height: $TARGET_HEIGHT
  }
}
layer {
  name: "Resample{r}"
  type: "Resample"
  bottom: "img{i}_nomean"
  top: "{blob}"
  resample_param {
    width: $ADAPTED_WIDTH
    height: $ADAPTED_HEIGHT
    type: LINEAR
    antialias: true
  }
}
"""

_TEMPLATE_OUTPUT = """\
layer {
  name: "Resample4"
  type: "Resample"
  bottom: "disp"
  top: "disp_resize"
  resample_param {
    width: $TARGET_WIDTH
    height: $TARGET_HEIGHT
    type: LINEAR
    antialias: true
  }
}
layer {
  name: "disp_final"
  type: "Power"
  bottom: "disp_resize"
  top: "disp_final"
  power_param {
    scale: -$SCALE_WIDTH
  }
}
layer {
  name: "PFMWriter1"
  type: "PFMWriter"
  bottom: "disp_final"
  writer_param {
    folder: "."
    prefix: "dispnetc-pred-"
    suffix: ""
  }
}
"""


def dispnetc_template() -> str:
    """The text of ``prototxt/dispnetc_deploy.tpl.prototxt``: the generated DispNetC deploy net without its Input
    and input Power layers, between the fork's input layers and its output layers (see the file's header)."""
    from msfnet_caffe.models import dispnetc
    from msfnet_caffe.proto import from_dict, to_text

    spec = dispnetc()
    inputs = {layer["name"] for layer in spec.layers if layer["type"] == "Input"}
    body = [layer for layer in spec.layers
            if layer["type"] != "Input" and not (layer["type"] == "Power" and set(layer.get("bottom", ())) <= inputs)]
    sides = "".join(_TEMPLATE_SIDE.replace("{i}", str(i)).replace("{r}", str(i + 1)).replace("{blob}", blob)
                    for i, blob in enumerate(sorted(inputs, key=lambda n: n != "image_left")))
    return (_TEMPLATE_HEADER + _TEMPLATE_INPUT.replace("{scale_and_augment}", sides)
            + to_text(from_dict({"layer": body})) + _TEMPLATE_OUTPUT)


def main() -> int:
    """Writes ``prototxt/dispnetc_deploy.tpl.prototxt``."""
    from msfnet_caffe.files.atomic import write_atomically
    write_atomically(TEMPLATE_PATH, dispnetc_template().encode())
    print(TEMPLATE_PATH)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
