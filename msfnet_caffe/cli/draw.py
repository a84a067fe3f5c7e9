"""Draws a net as a Graphviz graph, like Caffe's ``python/draw_net.py``: layers as nodes, blobs as edges.

:func:`net_to_dot` builds the net (so the phase's include / exclude rules apply and every blob has its shape)
and returns DOT text. Each layer is a box labelled with its name, type and main parameters (the layer's
``describe()``) and filled with its ``draw_colour`` (loss layers: yellow); an edge runs from the layer that
produced a blob's value to each layer that reads it, labelled with the blob name and (by default) its Caffe
shape. In-place neuron layers (a ReLU whose top is its bottom, ...) are folded into the
label of the layer whose output they modify, as ``+ ReLU``: with a ReLU after every convolution MSFNet would
otherwise have twice the nodes. Net outputs (blobs no layer reads) end at an oval node of their own.

:func:`draw` writes ``.dot`` itself and other formats (``.png``, ``.svg``, ``.pdf``) through Graphviz's ``dot``
program, which must then be installed (Debian: ``apt-get install graphviz``).
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from msfnet_caffe.files.atomic import write_atomically
from msfnet_caffe.errors import MsfnetCaffeError
from msfnet_caffe.layers.base import shape_str

__all__ = ["DrawError", "RANKDIRS", "draw", "net_to_dot"]

RANKDIRS = ("LR", "TB", "BT", "RL")
RENDERED_FORMATS = ("png", "svg", "pdf")

_LOSS_COLOUR = "#ffcc00"


class DrawError(MsfnetCaffeError, ValueError):
    """The picture cannot be written (unknown format, Graphviz missing or failing)."""


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def net_to_dot(net, *, rankdir: str = "LR", shapes: bool = True) -> str:
    """DOT text of a built :class:`msfnet_caffe.net.Net` (see the module docstring)."""
    if rankdir not in RANKDIRS:
        raise DrawError(f"rankdir must be one of {', '.join(RANKDIRS)}, got {rankdir!r}")
    labels: dict[str, list[str]] = {}
    colours: dict[str, str] = {}
    producer: dict[str, str] = {}  # blob -> node of the layer that made its current value
    edges: list[tuple[str, str, str]] = []
    read: set[str] = set()
    for layer in net.layers:
        spec = layer.spec
        in_place = len(spec.bottoms) == 1 and spec.tops == spec.bottoms and spec.bottoms[0] in producer
        if in_place:
            labels[producer[spec.bottoms[0]]].append(f"+ {spec.type}")
            continue
        node = f"layer_{len(labels)}"
        labels[node] = [spec.name, f"({spec.type})", *layer.describe()]
        weight = net.loss_weights.get(spec.tops[0]) if spec.tops else None
        if weight:
            labels[node].append(f"loss weight {weight:g}")
        colours[node] = _LOSS_COLOUR if layer.is_loss else layer.draw_colour
        for bottom in spec.bottoms:
            edges.append((producer[bottom], node, bottom))
            read.add(bottom)
        for top in spec.tops:
            producer[top] = node
    lines = [f"digraph {_quote(net.name)} {{", f"  rankdir={rankdir};",
             '  node [shape=box, style="filled,rounded", fontname="Helvetica", fontsize=10];',
             '  edge [fontname="Helvetica", fontsize=8];']
    for node, label in labels.items():
        lines.append(f"  {node} [label={_quote(chr(10).join(label))}, fillcolor={_quote(colours[node])}];")
    for source, target, blob in edges:
        label = f"{blob}\n{shape_str(net.blob_shapes[blob])}" if shapes else blob
        lines.append(f"  {source} -> {target} [label={_quote(label)}];")
    for blob in net.outputs:
        if blob in read or blob not in producer:
            continue
        node = f"output_{blob}"
        lines.append(f"  {_quote(node)} [label={_quote(blob)}, shape=oval, style=filled, fillcolor=\"#ffffcc\"];")
        label = shape_str(net.blob_shapes[blob]) if shapes else ""
        lines.append(f"  {producer[blob]} -> {_quote(node)} [label={_quote(label)}];")
    lines.append("}")
    return "\n".join(lines) + "\n"


def draw(net, output: str | os.PathLike, *, rankdir: str = "LR", shapes: bool = True) -> Path:
    """Writes the net's picture to ``output``; the format is the file extension (.dot, .png, .svg, .pdf).

    The file appears whole or not at all (written next to it under a temporary name, then renamed)."""
    output = Path(output)
    fmt = output.suffix.lower().lstrip(".")
    if fmt not in ("dot", "gv", *RENDERED_FORMATS):
        raise DrawError(f"{output}: unknown picture format {output.suffix or '(none)'!r}; use .dot, "
                        f"{', '.join('.' + f for f in RENDERED_FORMATS)}")
    text = net_to_dot(net, rankdir=rankdir, shapes=shapes)
    if fmt in RENDERED_FORMATS:
        dot = shutil.which("dot")
        if dot is None:
            raise DrawError(f"{output}: rendering .{fmt} needs Graphviz's 'dot' program, which is not installed "
                            f"(apt-get install graphviz), or write a .dot file")
        result = subprocess.run([dot, f"-T{fmt}"], input=text.encode(), capture_output=True, check=False)
        if result.returncode != 0:
            raise DrawError(f"{output}: dot failed: {result.stderr.decode(errors='replace').strip()}")
        data = result.stdout
    else:
        data = text.encode()
    write_atomically(output, data)
    return output
