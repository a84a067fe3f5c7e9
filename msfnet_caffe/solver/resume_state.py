"""The snapshot's side file: what exact resumption needs beyond Caffe's ``.solverstate``.

Caffe's SolverState holds the iteration, the weights file, the history blobs and ``current_step``; a resumed
Caffe run draws different random numbers and restarts its data readers. To make N + N iterations equal 2N bit
for bit, every snapshot ``<prefix>_iter_<N>.solverstate`` gets a JSON companion ``<prefix>_iter_<N>.resume.json``
(the three files written together, the ``.solverstate`` renamed into place last: see ``Solver.snapshot``), read
back by ``Solver.restore`` when present::

    {
      "format": "msfnet-caffe resume state", "version": 2,
      "iter": N, "learned_net": "<prefix>_iter_N.caffemodel",
      "files": {
        "caffemodel": {"path": "<prefix>_iter_N.caffemodel", "bytes": int, "sha256": "<hex>"},
        "solverstate": {"path": "<prefix>_iter_N.solverstate", "bytes": int, "sha256": "<hex>"}
      },
      "rng": {
        "torch": "<base64 of torch.get_rng_state()>",
        "torch_cuda": "<base64 of torch.cuda.get_rng_state(device)>" | null,
        "numpy": {"keys": "<base64 of the 624 little-endian uint32 words>", "pos": int,
                  "has_gauss": int, "cached_gaussian": float},
        "python": [version, [625 ints], gauss_next]
      },
      "nets": {
        "train" | "test#<i>": {
          "generators": {"<layer>": "<base64 of Generator.get_state()>"},   one entry per distinct generator
          "data": {"<layer>": <layer.data_state()>}                           layers with data_state/load_data_state
        }
      }
    }

``"files"`` records the two Caffe files as the snapshot wrote them. Their formats carry no checksum, so a
resume checks both against it (:func:`check_snapshot_files`) before it reads them: a file that was cut, changed
or replaced by another run's since is an error naming it, not a run that goes on from damaged numbers. Version 1
side files (written before the record) are read as before, without the check.

A layer takes part in the data-state protocol by having both ``data_state() -> dict`` (JSON-serialisable) and
``load_data_state(state: dict)``. A real Caffe ``.solverstate`` has no side file: the run then continues with
fresh random and data state, as Caffe's would (logged).

Data-parallel runs (:mod:`.distributed`): ``"rng"`` and ``"nets"`` are rank 0's; the file adds
``"world_size": W`` and ``"other_ranks": [{"rng": ..., "nets": ...} of rank 1, ..., rank W - 1]`` (their random
streams differ: rank r seeds with random_seed + r). Resumed by W ranks, rank r takes its own entry. Resumed by
another number of ranks, every rank takes rank 0's data-layer state (StereoData's counts the items of all ranks,
so it is valid for any W) and rank r < W_saved its own random state, while the ranks that have none keep their
fresh one; that is logged, since the run then differs from the uninterrupted one.
"""
from __future__ import annotations

import base64
import json
import logging
import os
import random
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from msfnet_caffe.files.atomic import FileRecord, file_record, write_atomically
from msfnet_caffe.errors import MsfnetCaffeError

__all__ = ["FORMAT", "VERSION", "ResumeStateError", "apply_resume_state", "check_resume_iteration",
           "check_snapshot_files", "encode_resume_state", "load_resume_state", "local_resume_state",
           "read_resume_state", "resume_state_path", "write_resume_state"]

log = logging.getLogger("msfnet_caffe.solver")

FORMAT = "msfnet-caffe resume state"
VERSION = 2
READ_VERSIONS = (1, 2)
SNAPSHOT_FILES = ("caffemodel", "solverstate")


class ResumeStateError(MsfnetCaffeError, ValueError):
    """A side file that cannot be used; the message starts with its path."""


def resume_state_path(solverstate: str) -> str:
    """``x.solverstate`` → ``x.resume.json`` (any other name: the name + ``.resume.json``)."""
    base = solverstate[: -len(".solverstate")] if solverstate.endswith(".solverstate") else solverstate
    return base + ".resume.json"


def _encode(state: torch.Tensor) -> str:
    return base64.b64encode(state.cpu().numpy().tobytes()).decode("ascii")


def _decode(text: str) -> torch.Tensor:
    return torch.frombuffer(bytearray(base64.b64decode(text)), dtype=torch.uint8)


def _has_data_state(layer) -> bool:
    return callable(getattr(layer, "data_state", None)) and callable(getattr(layer, "load_data_state", None))


def _net_state(net) -> dict:
    generators: dict[str, str] = {}
    data: dict[str, dict] = {}
    seen: set[int] = set()
    for name, layer in zip(net.layer_names, net.layers):
        generator = layer.generator
        if generator is not None and id(generator) not in seen:
            seen.add(id(generator))
            generators[name] = _encode(generator.get_state())
        if _has_data_state(layer):
            data[name] = layer.data_state()
    return {"generators": generators, "data": data}


def _nets(solver) -> dict:
    return {"train": solver.net, **{f"test#{i}": net for i, net in enumerate(solver.test_nets)}}


def local_resume_state(solver) -> dict:
    """What this process needs to continue exactly: ``{"rng": ..., "nets": ...}`` of the side file."""
    numpy_state = np.random.get_state()
    python_state = random.getstate()
    cuda = solver.device.type == "cuda"
    return {
        "rng": {
            "torch": _encode(torch.get_rng_state()),
            "torch_cuda": _encode(torch.cuda.get_rng_state(solver.device)) if cuda else None,
            "numpy": {"keys": base64.b64encode(numpy_state[1].astype("<u4").tobytes()).decode("ascii"),
                      "pos": int(numpy_state[2]), "has_gauss": int(numpy_state[3]),
                      "cached_gaussian": float(numpy_state[4])},
            "python": [python_state[0], list(python_state[1]), python_state[2]],
        },
        "nets": {key: _net_state(net) for key, net in _nets(solver).items()},
    }


def encode_resume_state(path: str, solver, learned_net: str, files: Mapping[str, FileRecord],
                        rank_states: Sequence[dict] | None = None) -> bytes:
    """The side file of ``solver`` (its ``iter``, ``net``, ``test_nets``, ``device``) for ``path``: ``files``
    the snapshot's ``"caffemodel"`` and ``"solverstate"`` as written; ``rank_states``: every rank's
    :func:`local_resume_state`, in rank order, for a data-parallel run."""
    ranks = list(rank_states) if rank_states is not None else [local_resume_state(solver)]
    state = {"format": FORMAT, "version": VERSION, "iter": solver.iter, "learned_net": learned_net,
             "files": {role: {"path": files[role].path, "bytes": files[role].size, "sha256": files[role].sha256}
                       for role in SNAPSHOT_FILES},
             **ranks[0]}
    if len(ranks) > 1:
        state["world_size"] = len(ranks)
        state["other_ranks"] = ranks[1:]
    try:
        text = json.dumps(state, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ResumeStateError(f"{path}: a layer's data_state() is not JSON-serialisable: {error}") from None
    return text.encode("utf-8")


def write_resume_state(path: str, solver, learned_net: str, files: Mapping[str, FileRecord],
                       rank_states: Sequence[dict] | None = None) -> None:
    """Writes :func:`encode_resume_state` to ``path`` atomically."""
    write_atomically(path, encode_resume_state(path, solver, learned_net, files, rank_states))


def load_resume_state(path: str, iteration: int | None = None) -> dict:
    """The side file's contents, checked: its format, version and (unless None) its iteration, that of the
    ``.solverstate``."""
    try:
        with open(path, encoding="utf-8") as file:
            state = json.load(file)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ResumeStateError(f"{path}: not a resume state file ({error})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ResumeStateError(f"{path}: not a resume state file (no \"format\": \"{FORMAT}\")")
    version = state.get("version")
    if isinstance(version, bool) or version not in READ_VERSIONS:
        raise ResumeStateError(f"{path}: resume state version {state.get('version')!r}, this program reads "
                               f"versions {', '.join(map(str, READ_VERSIONS))}")
    if state["version"] >= 2:
        _check_file_records(path, state.get("files"))
    if iteration is not None:
        check_resume_iteration(path, state, iteration)
    world_size = state.get("world_size", 1)
    others = state.get("other_ranks", [])
    if (not isinstance(world_size, int) or isinstance(world_size, bool) or world_size < 1
            or not isinstance(others, list) or len(others) != world_size - 1):
        raise ResumeStateError(f"{path}: world_size {world_size!r} does not fit the {len(others)} entries of "
                               f"other_ranks (one per rank after rank 0)")
    return state


def check_resume_iteration(path: str, state: dict, iteration: int) -> None:
    """A side file's iteration must be that of its ``.solverstate``."""
    if state.get("iter") != iteration:
        raise ResumeStateError(f"{path}: written at iteration {state.get('iter')}, but the solver state is at "
                               f"iteration {iteration}")


def _check_file_records(path: str, files) -> None:
    ok = isinstance(files, dict) and all(
        isinstance(files.get(role), dict) and isinstance(files[role].get("path"), str)
        and isinstance(files[role].get("bytes"), int) and isinstance(files[role].get("sha256"), str)
        for role in SNAPSHOT_FILES)
    if not ok:
        raise ResumeStateError(f"{path}: damaged \"files\" record (each of {', '.join(SNAPSHOT_FILES)} needs "
                               f"\"path\", \"bytes\" and \"sha256\")")


def check_snapshot_files(path: str, state: dict, files: Mapping[str, str]) -> None:
    """Checks the snapshot's files (``files``: role → the path being resumed from, ``"solverstate"`` and,
    when it exists, ``"caffemodel"``) against the side file's record of them (``path``: the side file, ``state``
    its :func:`load_resume_state`); a version 1 side file has none. The first file whose size or SHA-256
    differs is a ResumeStateError naming it."""
    records = state.get("files")
    if records is None:
        log.info("%s has no record of its snapshot's files (written by an earlier version): they are not checked",
                 path)
        return
    for role in SNAPSHOT_FILES:
        if role not in files:
            continue
        name, record = files[role], records[role]
        actual = file_record(name)
        if actual.size != record["bytes"]:
            difference = f"{actual.size} bytes, the snapshot wrote {record['bytes']}"
        elif actual.sha256 != record["sha256"]:
            difference = "its SHA-256 differs from the one recorded when the snapshot was written"
        else:
            continue
        raise ResumeStateError(
            f"{name}: changed since the snapshot of iteration {state.get('iter')} was written ({difference}; "
            f"recorded in {path}): the file is damaged or another run wrote over it. Resume from another "
            f"snapshot, or remove {os.path.basename(path)} to resume from the files as they are, without the check "
            f"and with fresh random numbers")


def read_resume_state(path: str, solver) -> None:
    """Restores the RNGs and the data layers' state of ``solver`` from its side file (after the
    ``.solverstate``: the iteration must agree)."""
    apply_resume_state(path, load_resume_state(path, solver.iter), solver)


def apply_resume_state(path: str, state: dict, solver, rank: int = 0, world_size: int = 1) -> None:
    """Restores rank ``rank``'s (of ``world_size``) random and data-layer state from a :func:`load_resume_state`
    (``path`` names the file in messages; see the module docstring for another number of ranks)."""
    saved_world = state.get("world_size", 1)
    parts = [state, *state.get("other_ranks", [])]
    if saved_world == world_size:
        own, data_source = parts[rank], parts[rank]
    else:
        if rank == 0:
            fresh = f"; ranks {saved_world} to {world_size - 1} draw fresh random numbers" if world_size > \
                saved_world else ""
            log.warning("%s was written by %d ranks and is resumed by %d: the data continues where it stopped%s, "
                        "so the run differs from the uninterrupted one", path, saved_world, world_size, fresh)
        own = parts[rank] if rank < saved_world else None
        data_source = parts[0]
    try:
        if own is not None:
            _restore_rng(own["rng"], solver)
        nets = {key: (own["nets"].get(key) if own is not None else None, data_source["nets"].get(key))
                for key in _nets(solver)}
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as error:
        raise ResumeStateError(f"{path}: damaged random-number state ({type(error).__name__}: {error})") from None
    for key, net in _nets(solver).items():
        generators, data = nets[key]
        if own is not None:
            _restore_generators(path, key, net, generators)
        _restore_data(path, key, net, data)


def _restore_rng(rng: dict, solver) -> None:
    torch.set_rng_state(_decode(rng["torch"]))
    if rng["torch_cuda"] is not None and solver.device.type == "cuda":
        torch.cuda.set_rng_state(_decode(rng["torch_cuda"]), solver.device)
    numpy_state = rng["numpy"]
    keys = np.frombuffer(base64.b64decode(numpy_state["keys"]), dtype="<u4").astype(np.uint32)
    np.random.set_state(("MT19937", keys, numpy_state["pos"], numpy_state["has_gauss"],
                         numpy_state["cached_gaussian"]))
    version, internal, gauss_next = rng["python"]
    random.setstate((version, tuple(internal), gauss_next))


def _restore_generators(path: str, key: str, net, saved: dict | None) -> None:
    if saved is None:
        log.warning("%s: no state for net %s: its generators and data layers start afresh", path, key)
        return
    layers = dict(zip(net.layer_names, net.layers))
    for name, encoded in saved.get("generators", {}).items():
        layer = layers.get(name)
        if layer is None or layer.generator is None:
            log.warning("%s: net %s has no layer '%s' with a generator: its saved generator state is ignored",
                        path, key, name)
            continue
        layer.generator.set_state(_decode(encoded))


def _restore_data(path: str, key: str, net, saved: dict | None) -> None:
    if saved is None:
        return  # warned about with the generators (or a resume by another number of ranks, warned about)
    layers = dict(zip(net.layer_names, net.layers))
    data = saved.get("data", {})
    for name, layer in layers.items():
        if not _has_data_state(layer):
            continue
        if name not in data:
            log.warning("%s: no data state for layer '%s' of net %s: it starts afresh", path, name, key)
            continue
        layer.load_data_state(data[name])
    for name in data:
        if name not in layers or not _has_data_state(layers[name]):
            log.warning("%s: net %s has no data layer '%s': its saved data state is ignored", path, key, name)
