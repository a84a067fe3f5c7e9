"""Caffe's Net on PyTorch: a prototxt file becomes an ``nn.Module`` with Caffe's blob/top/bottom semantics.

``Net(model, phase)`` follows ``Net::Init``:

- the NetState (phase, level, stages) selects layers by their include / exclude rules (``StateMeetsRule``);
- net-level ``input`` / ``input_shape`` / ``input_dim`` declare fed blobs, as do Input layers;
- layers are set up in file order; a bottom must have been produced by an earlier layer; a top that repeats
  the bottom of the same index is in place (the blob name is rebound to the new tensor: no tensor autograd
  needs is ever mutated); any other top name that already exists is an error;
- blobs that no later layer consumes are the outputs; a loss layer's first top has loss_weight 1 unless the
  prototxt gives ``loss_weight`` (one per top), every other top 0;
- parameters with the same ``param { name: ... }`` are one shared ``nn.Parameter`` (Caffe shares data and
  diff, so the gradient is the sum over the uses);
- ``propagate_down: false`` on a bottom stops the gradient there (the bottom is detached for that layer).

Gradients come from autograd wherever they are asked for, so ``force_backward`` is accepted and changes
nothing. Where Caffe would insert a Split layer (a blob value read by several layers), each reader gets its own
alias of the value, recorded under Caffe's split blob name (``<blob>_<producer>_<top index>_split_<k>``) in
``blob_history``, so each branch's gradient can be read as in Caffe (with ``keep_history=True``; by default the
readers share the value and autograd sums their gradients, as Caffe's Split backward does).

A legacy file whose layers are V1 ``layers { }`` is upgraded first, as Caffe's UpgradeNetAsNeeded does
(:mod:`msfnet_caffe.proto.upgrade`; the upgrade is logged). A layer type that Caffe or the fork defines but this
project does not implement fails when its layer is built (an excluded layer is never built).

Shape inference runs at build time and logs Caffe's lines (``Top shape: 2 6 9 11 (1188)``); ``Net.reshape``
runs it again for new fed shapes, as Caffe's ``Net::Reshape`` does. Every error is a SchemaError or LayerError
that names the file, line and column, and the layer and blob concerned.

Memory: a forward without gradients lets go of each blob once the last layer that reads it has run (the outputs,
the fed blobs and the weighted tops stay), so inference holds only what is still to be read; Caffe keeps every
blob, which ``keep_blobs=True`` (or ``keep_history=True``) restores for inspection. A forward with autograd keeps
every blob, as the backward needs most of them.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Iterable, Mapping, NamedTuple

import torch
from torch import nn

from msfnet_caffe.layers import registry
from msfnet_caffe.layers.base import Layer, LayerError, Shape, count, shape_str
from msfnet_caffe.proto.caffe import BLOB_SHAPE, NET_STATE, DimCheckMode, Phase
from msfnet_caffe.errors import LocatedError, OutOfMemoryError, allocation_failure
from msfnet_caffe.runtime.memory import MemoryEstimate
from msfnet_caffe.proto import Kind, Location, Message, MessageSchema, Params, field, parse_path_or_text
from msfnet_caffe.proto.caffe_layers import V1_LAYER_PARAMETER
from msfnet_caffe.proto.upgrade import upgrade_net

__all__ = ["Net", "NetError", "ParamInfo", "out_of_memory"]

log = logging.getLogger("msfnet_caffe.net")


def _available_memory() -> str:
    """``; MemAvailable 3.2 GiB`` from /proc/meminfo (nothing where it cannot be read), and the process's
    address-space limit where one is set (``ulimit -v``, ``prlimit --as``)."""
    text = ""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    text = f"; MemAvailable {int(line.split()[1]) * 1024 / 2 ** 30:.2f} GiB"
                    break
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource

        limit = resource.getrlimit(resource.RLIMIT_AS)[0]
        if limit != resource.RLIM_INFINITY:
            text += f", the process's address-space limit {limit / 2 ** 30:.2f} GiB"
    except (ImportError, OSError, ValueError):
        pass
    return text


def out_of_memory(where: str, requested: int, shape=None) -> OutOfMemoryError:
    """The one-line error of a failed allocation ``where`` (``in layer 'conv1' (Convolution)``) of
    ``requested`` bytes (0: unknown), at an input of ``shape``."""
    at = f" at input {'×'.join(str(d) for d in shape)}" if shape is not None else ""
    need = f": needed {requested} bytes ({requested / 2 ** 30:.2f} GiB) more" if requested else ""
    return OutOfMemoryError(f"out of memory {where}{at}{need}{_available_memory()}: run it on smaller inputs, or "
                            f"where more memory is free")


class NetError(LocatedError, ValueError):
    """A net-level problem (not tied to one layer): the message starts with ``file:line:column`` when it is about
    the prototxt (``location`` None: about a call, e.g. a missing or mis-shaped feed of :meth:`Net.forward`)."""

    def __init__(self, location: Location | None, message: str):
        super().__init__(location, message)


def net_parameter_schema() -> MessageSchema:
    """NetParameter with the LayerParameter of the currently registered layer types."""
    return MessageSchema(
        "NetParameter",
        field("name", Kind.STRING, ""),
        field("input", Kind.STRING, repeated=True),
        field("input_shape", Kind.MESSAGE, repeated=True, message=BLOB_SHAPE),
        field("input_dim", Kind.INT32, repeated=True),
        field("force_backward", Kind.BOOL, False),
        field("state", Kind.MESSAGE, message=NET_STATE),
        field("debug_info", Kind.BOOL, False),
        field("layer", Kind.MESSAGE, repeated=True, message=registry.layer_parameter_schema()),
        field("layers", Kind.MESSAGE, repeated=True, message=V1_LAYER_PARAMETER),  # legacy; upgraded on reading
    )


@dataclass(frozen=True)
class ParamInfo:
    """A learnable parameter as the solver sees it (Caffe's learnable_params_ with their ParamSpecs)."""

    layer: str
    index: int
    parameter: nn.Parameter
    lr_mult: float
    decay_mult: float


class _Blobs(dict):
    """``Net.blobs``: blob name -> its value in the last pass. A name a pass without gradients let go of (see
    :meth:`Net.forward`) is a KeyError that says so."""

    def __init__(self, *args):
        super().__init__(*args)
        self.released: set[str] = set()

    def __missing__(self, name: str):
        if name in self.released:
            raise KeyError(f"blob {name!r} was let go of after its last reader, as a pass without gradients does; "
                           f"build the Net with keep_blobs=True to keep every blob") from None
        raise KeyError(name)


class _BlobReader(NamedTuple):
    """A layer reading a blob: the layer's index in the net and the bottom's index in the layer."""

    layer: int
    bottom: int


@dataclass
class _BlobVersion:
    """One value of a blob (an in-place top gives its blob a new value): the layer that produced it (``"input"``
    for a net input), the top's index there and the layers that read this value, in net order."""

    blob: str
    producer: str
    top_index: int
    readers: list[_BlobReader]
    producer_index: int = -1  # the producing layer's index; -1 for a net input


def _rule_met(rule: Params, phase: Phase, level: int, stages: frozenset[str]) -> bool:
    """Caffe's Net::StateMeetsRule."""
    if rule.is_set("phase") and rule.phase != phase:
        return False
    if rule.is_set("min_level") and level < rule.min_level:
        return False
    if rule.is_set("max_level") and level > rule.max_level:
        return False
    if any(stage not in stages for stage in rule.stage):
        return False
    return not any(stage in stages for stage in rule.not_stage)


class Net(nn.Module):
    """A Caffe network built from prototxt (a path, prototxt text, or a parsed Message; a str that looks like a
    file name but names none is a FileNotFoundError naming it).

    ``forward(**feeds)`` takes the fed blobs by name (net inputs and Input layers' tops) and returns the output
    blobs by name; afterwards ``blobs`` holds every blob of that pass (its last value; after a pass without
    gradients only the outputs, the fed blobs and the weighted tops, unless ``keep_blobs=True``) and, with
    ``keep_history=True``, ``blob_history`` every value a blob name was bound to, in order (more than one for
    in-place layers) and the split readers' aliases (else it is empty). ``layers`` / ``layer_names`` are in
    execution order, ``params[layer]`` is the layer's list of Caffe blobs (weight, bias) in Caffe's shapes.
    A layer may have no name, as in Caffe: its ``layer_names`` entry is ``""`` and messages call it by its
    index (``layer #7 (Silence)``); the Net keys its own per-layer state by index. :meth:`reshape` gives the fed
    blobs new shapes (one net for inputs of any size).
    """

    def __init__(self, model: str | os.PathLike | Message, phase: Phase | int | str = Phase.TEST, *, level: int = 0,
                 stages: Iterable[str] = (), seed: int | None = None, keep_history: bool = False,
                 in_place: bool = True, keep_blobs: bool = False):
        super().__init__()
        # Keep every blob of a pass without gradients in ``blobs``, as Caffe does; by default such a pass lets go
        # of a blob once its last reader has run (see forward), so that inference holds only what is still to
        # be read. A pass with autograd keeps every blob either way (the backward holds most of them).
        self.keep_blobs = keep_blobs
        # Every value of every blob and the split readers' own views (tests, debugging); off by default, since
        # holding the values an in-place layer replaced costs memory and time that Caffe does not spend.
        self.keep_history = keep_history
        # Let in-place layers write over their bottom's tensor where that is safe (see forward); False keeps
        # every value in its own tensor, as keep_history does.
        self.in_place = in_place
        message = upgrade_net(self._load(model))  # legacy V1 `layers { }` become `layer { }`, as in Caffe
        net = net_parameter_schema().read(message)
        self.name = net.name
        self.phase = Phase.of(phase)
        self.level = level
        self.stages = frozenset(stages)
        self.force_backward = net.force_backward
        generator = torch.Generator()
        generator.manual_seed(seed if seed is not None else torch.initial_seed())

        self.layers = nn.ModuleList()
        self.layer_names: list[str] = []
        self.blob_shapes: dict[str, Shape] = {}
        self.fed_blobs: dict[str, Shape] = {}
        self.loss_weights: dict[str, float] = {}
        self._param_infos: list[ParamInfo] = []
        # Layer index -> its bottoms with propagate_down: false (by index: names can be "" and repeat).
        self._detached_bottoms: dict[int, tuple[int, ...]] = {}
        # Layer index -> (without autograd, with autograd): whether its top 0 may be written over bottom 0's
        # tensor (see _plan_in_place); only the layers where either is true.
        self._in_place_modes: dict[int, tuple[bool, bool]] = {}
        # The current value of each blob, and every value in the order they were made.
        self._versions: dict[str, _BlobVersion] = {}
        self._all_versions: list[_BlobVersion] = []
        self._declare_net_inputs(net, message.location)
        shared: dict[str, ParamInfo] = {}
        for layer_params in net.layer:
            if not self._included(layer_params):
                continue
            layer = self._create(layer_params)
            self._connect(layer, generator, shared)
        # The outputs: blobs whose last value no layer reads (Caffe's remaining available blobs).
        self.outputs = [name for name, version in self._versions.items() if not version.readers]
        # Caffe's InsertSplits naming: the k-th reader of a value read more than once.
        self._split_names: dict[_BlobReader, str] = {}
        for version in self._all_versions:
            if len(version.readers) > 1:
                for k, reader in enumerate(version.readers):
                    self._split_names[reader] = f"{version.blob}_{version.producer}_{version.top_index}_split_{k}"
        self._released_after = self._plan_release()
        log.info("Network initialization done.")

    # --- building -------------------------------------------------------------------------------------------

    @staticmethod
    def _load(model: str | os.PathLike | Message) -> Message:
        """A Message as is; else a path or prototxt text (:func:`~msfnet_caffe.proto.parse_path_or_text`: a str
        that looks like a file name and names none is a FileNotFoundError, not a syntax error)."""
        if isinstance(model, Message):
            return model
        return parse_path_or_text(model, "net")[0]

    def _declare_net_inputs(self, net: Params, location: Location) -> None:
        """Net-level ``input`` with ``input_shape`` (one per input) or ``input_dim`` (four per input)."""
        names = list(net.input)
        if not names:
            if net.input_shape or net.input_dim:
                raise NetError(location, "input_shape / input_dim given without input names")
            return
        if net.input_shape and net.input_dim:
            raise NetError(net.location_of("input_dim"), "give input_shape or input_dim, not both")
        if net.input_shape:
            if len(net.input_shape) != len(names):
                raise NetError(net.location_of("input_shape"), f"{len(names)} inputs but {len(net.input_shape)} "
                                                               f"input_shape entries")
            shapes = [tuple(s.dim) for s in net.input_shape]
        else:
            if len(net.input_dim) != 4 * len(names):
                raise NetError(net.location_of("input_dim"), f"{len(names)} inputs need {4 * len(names)} "
                                                             f"input_dim values, got {len(net.input_dim)}")
            dims = list(net.input_dim)
            shapes = [tuple(dims[4 * i: 4 * i + 4]) for i in range(len(names))]
        for name, shape in zip(names, shapes):
            if name in self.blob_shapes:
                raise NetError(net.location_of("input"), f"input '{name}' is declared twice")
            self.blob_shapes[name] = shape
            self.fed_blobs[name] = shape
            self._new_version(name, "input", names.index(name), -1)
            log.info("Input %s: %s", name, shape_str(shape))

    def _included(self, layer: Params) -> bool:
        """Caffe's FilterNet: include rules (any met keeps) or exclude rules (any met drops), not both."""
        if layer.include and layer.exclude:
            raise LayerError(layer.location, layer.name, layer.type,
                             "specify either include rules or exclude rules, not both", layer_index=len(self.layers))
        if layer.include:
            return any(_rule_met(r, self.phase, self.level, self.stages) for r in layer.include)
        return not any(_rule_met(r, self.phase, self.level, self.stages) for r in layer.exclude)

    def _create(self, layer_params: Params) -> Layer:
        # Caffe gives every layer the net's phase. A layer may have no name (Caffe's Net::Init never asks for
        # one): it keeps the name "" and is told apart by its index, so any number of them may be nameless.
        layer = registry.create_layer(layer_params, phase=self.phase, index=len(self.layers))
        if layer.spec.name and layer.spec.name in self.layer_names:
            raise layer.error(f"a layer named '{layer.spec.name}' already exists")
        return layer

    def _connect(self, layer: Layer, generator: torch.Generator,
                 shared: dict[str, ParamInfo]) -> None:
        spec = layer.spec
        log.info("Creating Layer %s", spec.name)
        for bottom in spec.bottoms:
            if bottom not in self.blob_shapes:
                known = ", ".join(self.blob_shapes) or "none"
                raise layer.error(f"unknown bottom blob '{bottom}' (blobs so far: {known})",
                                  spec.layer.location_of("bottom"))
            log.info("%s <- %s", spec.name, bottom)
        for index, top in enumerate(spec.tops):
            in_place = index < len(spec.bottoms) and spec.bottoms[index] == top
            if top in self.blob_shapes and not in_place:
                raise layer.error(f"top blob '{top}' is produced by more than one layer (not in place)",
                                  spec.layer.location_of("top"))
            log.info("%s -> %s", spec.name, top)
        propagate = list(spec.layer.propagate_down)
        if propagate and len(propagate) != len(spec.bottoms):
            raise layer.error(f"propagate_down must be given once per bottom ({len(spec.bottoms)}), got "
                              f"{len(propagate)}", spec.layer.location_of("propagate_down"))
        self._detached_bottoms[len(self.layers)] = tuple(i for i, flag in enumerate(propagate) if not flag)
        log.info("Setting up %s", spec.name)
        top_shapes = layer.setup([self.blob_shapes[b] for b in spec.bottoms], generator)
        layer.generator = generator
        for index, bottom in enumerate(spec.bottoms):
            self._versions[bottom].readers.append(_BlobReader(len(self.layers), index))
        self._plan_in_place(layer)
        weights = self._loss_weights(layer)
        for index, (top, shape, weight) in enumerate(zip(spec.tops, top_shapes, weights)):
            self.blob_shapes[top] = shape
            self._new_version(top, spec.name, index, len(self.layers))
            log.info("Top shape: %s", shape_str(shape))
            if weight:
                self.loss_weights[top] = weight
                log.info("    with loss weight %s", weight)
        if layer.feeds_tops:
            for top, shape in zip(spec.tops, top_shapes):
                self.fed_blobs[top] = shape
        self._share_params(layer, shared)
        self.layers.append(layer)
        self.layer_names.append(spec.name)

    def _plan_in_place(self, layer: Layer) -> None:
        """Whether this layer's forward may write its top 0 over bottom 0's tensor, without and with autograd;
        called after its reads were recorded, before its tops are. Caffe's in-place layers (top 0 named as
        bottom 0) qualify when the layer can compute so (``can_compute_in_place``), the value it replaces is read
        by no other layer (an earlier reader could hold it, or a view of it, for its backward or as its own top),
        is not detached for it (``propagate_down: false``), and came from a layer whose top may be overwritten
        (``may_overwrite_top``: a tensor of its own, and with autograd not read by that layer's backward); fed
        blobs never qualify, since the caller owns them."""
        spec = layer.spec
        if not spec.bottoms or not spec.tops or spec.bottoms[0] != spec.tops[0]:
            return
        if 0 in self._detached_bottoms[len(self.layers)]:
            return
        version = self._versions[spec.bottoms[0]]
        if version.producer == "input" or version.readers != [_BlobReader(len(self.layers), 0)]:
            return
        # The value's producer: the latest layer with this top (a blob's current value is its latest top).
        producer = next(self.layers[i] for i in reversed(range(len(self.layers)))
                        if version.blob in self.layers[i].spec.tops)
        if producer.feeds_tops:
            return
        modes = tuple(layer.can_compute_in_place(autograd) and producer.may_overwrite_top(version.top_index, autograd)
                      for autograd in (False, True))
        if any(modes):
            self._in_place_modes[len(self.layers)] = modes

    def _plan_release(self) -> dict[int, tuple[str, ...]]:
        """Layer index -> the blobs a pass without gradients lets go of once that layer has run: the values whose
        last reader it is, unless the layer rebinds the name (in place: the name then holds its new value).
        Fed blobs (the caller holds them) and weighted tops (:meth:`loss` reads them) are kept."""
        plan: dict[int, list[str]] = {}
        for version in self._all_versions:
            if not version.readers or version.blob in self.fed_blobs or version.blob in self.loss_weights:
                continue
            last = version.readers[-1].layer
            if version.blob not in self.layers[last].spec.tops:
                plan.setdefault(last, []).append(version.blob)
        return {index: tuple(names) for index, names in plan.items()}

    def _new_version(self, blob: str, producer: str, top_index: int, producer_index: int) -> None:
        version = _BlobVersion(blob, producer, top_index, [], producer_index)
        self._versions[blob] = version
        self._all_versions.append(version)

    @staticmethod
    def _loss_weights(layer: Layer) -> list[float]:
        spec = layer.spec
        given = list(spec.layer.loss_weight)
        if given:
            if len(given) != len(spec.tops):
                raise layer.error(f"loss_weight must be given once per top ({len(spec.tops)}), got {len(given)}",
                                  spec.layer.location_of("loss_weight"))
            return given
        return [1.0 if layer.is_loss and i == 0 else 0.0 for i in range(len(spec.tops))]

    def _share_params(self, layer: Layer, shared: dict[str, ParamInfo]) -> None:
        """Caffe's AppendParam: ParamSpec names share blobs (``shared``: name -> the owner's ParamInfo);
        lr_mult / decay_mult go with each owner."""
        specs = list(layer.spec.layer.param)
        if len(specs) > len(layer.blobs):
            raise layer.error(f"{len(specs)} param specs but the layer has {len(layer.blobs)} blobs",
                              layer.spec.layer.location_of("param"))
        for index, blob in enumerate(layer.blobs):
            spec = specs[index] if index < len(specs) else None
            name = spec.name if spec is not None else ""
            if name and name in shared:
                owner = shared[name]
                if owner.parameter.shape != blob.shape:
                    # Caffe's PERMISSIVE mode would share equal counts of different shapes; not supported here.
                    mode = "" if spec.share_mode == DimCheckMode.STRICT else " (PERMISSIVE sharing of " \
                        "differently shaped parameters is not supported)"
                    raise layer.error(f"shared parameter '{name}' has shape {list(blob.shape)} here but "
                                      f"{list(owner.parameter.shape)} in layer '{owner.layer}' (blob "
                                      f"{owner.index}){mode}",
                                      spec.location)
                layer.blobs[index] = owner.parameter
                continue
            lr_mult = spec.lr_mult if spec is not None else 1.0
            decay_mult = spec.decay_mult if spec is not None else 1.0
            info = ParamInfo(layer.spec.name, index, blob, lr_mult, decay_mult)
            self._param_infos.append(info)
            if name:
                shared[name] = info

    # --- running --------------------------------------------------------------------------------------------

    @property
    def params(self) -> dict[str, list[nn.Parameter]]:
        """Layer name -> its Caffe blobs, for the layers that have any. Layers without a name share the key
        ``""`` (the last of them wins, as in pycaffe's ``net.params``); ``layers[i].blobs`` reaches each."""
        return {name: list(layer.blobs) for name, layer in zip(self.layer_names, self.layers) if len(layer.blobs)}

    @property
    def split_blob_names(self) -> list[str]:
        """The blob names Caffe's inserted Split layers would have (see the module docstring)."""
        return list(self._split_names.values())

    def close(self) -> None:
        """Releases what the layers keep running between passes (:meth:`Layer.close`: the data layers' worker
        processes). Call it when done with a net whose data layers load with workers: the workers leave with
        their owner, but not before interpreter exit, where multiprocessing's joining them can wait for ever."""
        for layer in self.layers:
            layer.close()

    def learnable_params(self) -> list[ParamInfo]:
        """The parameters the solver updates (shared ones once, with their owner's multipliers)."""
        return list(self._param_infos)

    def layer(self, name: str) -> Layer:
        try:
            return self.layers[self.layer_names.index(name)]
        except ValueError:
            raise KeyError(f"net {self.name!r} has no layer {name!r}") from None

    def reshape(self, **input_shapes: Iterable[int]) -> None:
        """Caffe's ``Net::Reshape`` after its fed blobs were reshaped (pycaffe's ``net.blobs['x'].reshape(...)``
        then ``net.reshape()``): gives the named fed blobs (net inputs, Input layers' tops) new shapes and runs
        every layer's shape rule and its checks again (:meth:`Layer.reshape`), keeping the parameters, so that
        one net serves inputs of any size. ``blob_shapes`` and ``fed_blobs`` then hold the new shapes; a shape
        a layer refuses is its LayerError, and leaves the net as it was."""
        fed, shapes, _ = self._propagate_shapes(input_shapes)
        self.fed_blobs, self.blob_shapes = fed, shapes
        self.blobs, self.blob_history = {}, {}  # the last pass's values have the old shapes

    def _propagate_shapes(self, input_shapes: Mapping[str, Iterable[int]]):
        """The fed shapes with ``input_shapes`` applied, every blob's (last) shape and each layer's (bottom shapes,
        top shapes) (None for a layer whose tops are fed), by every layer's shape rule; nothing is changed."""
        unknown = sorted(name for name in input_shapes if name not in self.fed_blobs)
        if unknown:
            raise NetError(None, f"net {self.name!r}: reshape takes the fed blobs {sorted(self.fed_blobs)}, not "
                                 f"{unknown}")
        fed = dict(self.fed_blobs)
        for name, shape in input_shapes.items():
            shape = tuple(int(d) for d in shape)
            if any(d < 0 for d in shape):
                raise NetError(None, f"net {self.name!r}: blob '{name}' cannot take the negative shape {list(shape)}")
            fed[name] = shape
        shapes = dict(fed)
        per_layer: list[tuple[list[Shape], list[Shape]] | None] = []
        for layer in self.layers:
            if layer.feeds_tops:
                per_layer.append(None)
                continue
            bottoms = [shapes[bottom] for bottom in layer.spec.bottoms]
            tops = layer.reshape(bottoms)
            shapes.update(zip(layer.spec.tops, tops))
            per_layer.append((bottoms, tops))
        return fed, shapes, per_layer

    def memory_estimate(self, **input_shapes: Iterable[int]) -> MemoryEstimate:
        """The bytes a forward without gradients and a forward + backward need at the current fed shapes, or at
        ``input_shapes`` (as :meth:`reshape` takes them; the net is not changed), from the shapes alone
        (:mod:`msfnet_caffe.runtime.memory`). The forward follows this net's own plan: the blobs alive at once as
        :meth:`forward` lets go of them, in-place layers writing over their bottom, plus the running layer's
        workspace (:meth:`Layer.workspace_bytes`); the forward + backward keeps every blob and adds the
        gradients alive at once, walking the layers backwards, and the parameters' gradients."""
        fed, _, per_layer = self._propagate_shapes(input_shapes)
        unique = {id(p): p for p in self.parameters()}
        itemsize = next((p.element_size() for p in unique.values()), 4)
        parameters = sum(p.numel() * p.element_size() for p in unique.values())

        def new_tops(index: int, autograd: bool) -> list[int]:
            layer, (bottoms, tops) = self.layers[index], per_layer[index]
            sizes = list(layer.top_bytes(bottoms, tops, itemsize))
            modes = self._in_place_modes.get(index) if self.in_place and not self.keep_history else None
            if modes is not None and modes[autograd]:
                sizes[0] = 0  # written over its bottom's tensor
            return sizes

        fed_bytes = sum(count(shape) * itemsize for shape in fed.values())
        # A forward without gradients: what is alive before, during and after each layer.
        live, forward_peak, current = fed_bytes, fed_bytes, {}
        release = {} if self.keep_blobs or self.keep_history else self._released_after
        for index, layer in enumerate(self.layers):
            if per_layer[index] is None:
                continue
            sizes = new_tops(index, False)
            bottoms, tops = per_layer[index]
            forward_peak = max(forward_peak, live + sum(sizes) + layer.workspace_bytes(bottoms, tops, itemsize))
            live += sum(sizes)
            for top, size in zip(layer.spec.tops, sizes):
                if size and top in current and top in layer.spec.bottoms:
                    live -= current[top]  # an in-place top in a tensor of its own: the old value goes
                current[top] = current.get(top, 0) if not size else size
            for name in release.get(index, ()):
                live -= current.pop(name, 0)
        # A forward + backward: every blob stays; then the gradients, from the last layer back to the first.
        version_bytes: dict[int, int] = {}
        for version in self._all_versions:
            if version.producer_index >= 0 and per_layer[version.producer_index] is not None:
                sizes = new_tops(version.producer_index, True)
                version_bytes[id(version)] = sizes[version.top_index]
        activations = fed_bytes + sum(version_bytes.values())
        workspace = max((self.layers[i].workspace_bytes(*per_layer[i], itemsize) for i in range(len(self.layers))
                         if per_layer[i] is not None), default=0)
        needs_grad = self._versions_needing_grad()
        by_reader = self._value_read_by()
        gradients, parameter_grads, backward_peak = 0, 0, 0
        alive: dict[int, int] = {}
        counted: set[int] = set()
        for index in range(len(self.layers) - 1, -1, -1):
            layer = self.layers[index]
            if per_layer[index] is None:
                continue
            bottoms, _ = per_layer[index]
            for j, shape in enumerate(bottoms):
                version = by_reader[(index, j)]
                if j in self._detached_bottoms[index] or id(version) not in needs_grad or id(version) in alive:
                    continue
                alive[id(version)] = count(shape) * itemsize
                gradients += alive[id(version)]
            for blob in layer.blobs:
                if blob.requires_grad and id(blob) not in counted:
                    counted.add(id(blob))
                    parameter_grads += blob.numel() * blob.element_size()
            backward_peak = max(backward_peak, gradients + parameter_grads)
            for version in self._all_versions:
                if version.producer_index == index:
                    gradients -= alive.pop(id(version), 0)
        training = max(activations + workspace, activations + backward_peak)
        return MemoryEstimate(parameters, forward_peak, training)

    def _value_read_by(self) -> dict[tuple[int, int], _BlobVersion]:
        """(layer index, bottom index) -> the blob value that bottom reads."""
        return {(reader.layer, reader.bottom): version for version in self._all_versions for reader in version.readers}

    def _versions_needing_grad(self) -> set[int]:
        """The blob values a backward computes a gradient for (by ``id``): those that depend on a learnable
        parameter through bottoms that are not detached."""
        needing: set[int] = set()
        by_reader = self._value_read_by()
        for index, layer in enumerate(self.layers):
            learns = any(blob.requires_grad for blob in layer.blobs)
            reads = any(id(by_reader[(index, j)]) in needing for j in range(len(layer.spec.bottoms))
                        if j not in self._detached_bottoms[index])
            if learns or reads:
                needing.update(id(v) for v in self._all_versions if v.producer_index == index)
        return needing

    def forward(self, **feeds: torch.Tensor) -> dict[str, torch.Tensor]:
        missing = [name for name in self.fed_blobs if name not in feeds]
        unknown = [name for name in feeds if name not in self.fed_blobs]
        if missing or unknown:
            problems = (f"; missing {missing}" if missing else "") + (f"; unknown {unknown}" if unknown else "")
            raise NetError(None, f"net {self.name!r}: feed exactly the blobs {sorted(self.fed_blobs)}{problems}")
        for name, shape in self.fed_blobs.items():
            if tuple(feeds[name].shape) != shape:
                raise NetError(None, f"net {self.name!r}: blob '{name}' is declared {list(shape)}, fed "
                                     f"{list(feeds[name].shape)} (net.reshape({name}=...) gives it another shape)")
        # Drop the previous pass's values first: holding them while this pass allocates its own would double
        # the peak memory (Caffe overwrites its blobs in place).
        self.blobs, self.blob_history = _Blobs(), {}
        blobs = _Blobs(feeds)
        release = {} if torch.is_grad_enabled() or self.keep_blobs or self.keep_history else self._released_after
        history: dict[str, list[torch.Tensor]] = {name: [value] for name, value in feeds.items()}
        for layer_index, layer in enumerate(self.layers):
            spec = layer.spec
            if layer.feeds_tops:
                continue
            detached = self._detached_bottoms[layer_index]
            bottoms = []
            for i, name in enumerate(spec.bottoms):
                value = blobs[name]
                split = self._split_names.get((layer_index, i)) if self.keep_history else None
                if split is not None:
                    value = value.view_as(value)  # this reader's own node: its gradient is the branch's
                    history[split] = [value]
                bottoms.append(value.detach() if i in detached else value)
            modes = self._in_place_modes.get(layer_index) if self.in_place and not self.keep_history else None
            try:
                if modes is not None and modes[torch.is_grad_enabled()]:
                    # Caffe's top == bottom: the layer writes its top over the value it replaces (no other layer
                    # reads that value; see _plan_in_place), which saves a pass's allocation and memory traffic.
                    layer.overwrite_bottom = True
                    try:
                        outputs = layer(*bottoms)
                    finally:
                        layer.overwrite_bottom = False
                else:
                    outputs = layer(*bottoms)
            except (RuntimeError, MemoryError, LocatedError) as error:
                requested = allocation_failure(error)
                if requested is None:
                    raise
                raise out_of_memory(f"in {spec.subject}", requested, bottoms[0].shape if bottoms else None) from None
            for top, value in zip(spec.tops, outputs):
                blobs[top] = value
                if self.keep_history:
                    history.setdefault(top, []).append(value)
            del bottoms, outputs
            for name in release.get(layer_index, ()):
                del blobs[name]
                blobs.released.add(name)
        self.blobs = blobs
        self.blob_history = history if self.keep_history else {}
        return {name: blobs[name] for name in self.outputs}

    def loss(self, outputs: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        """The objective: Σ loss_weight · Σ top over the weighted tops of the last forward."""
        blobs = self.blobs if outputs is None else outputs
        terms = [weight * blobs[name].sum() for name, weight in self.loss_weights.items()]
        if not terms:
            raise NetError(None, f"net {self.name!r} has no loss (no top with a loss weight)")
        return torch.stack(terms).sum()
