"""Small helpers of the per-layer tests: write a ``layer { ... }`` block, build and set up its layer, and
locate text in it."""
from __future__ import annotations

from msfnet_caffe.layers.registry import build_layer
from msfnet_caffe.proto import parse


def layer_text(type_name, bottoms=("data",), tops=("out",), body="", name="l"):
    """A ``layer { ... }`` block; ``body`` is pasted in before the closing brace."""
    lines = [f'  name: "{name}"', f'  type: "{type_name}"']
    lines += [f'  bottom: "{b}"' for b in bottoms] + [f'  top: "{t}"' for t in tops]
    return "layer {\n" + "\n".join(lines) + "\n" + body + "}\n"


def build(text):
    return build_layer(parse(text, "net.prototxt")["layer"])


def make(text, *bottom_shapes):
    layer = build(text)
    return layer, layer.setup([tuple(s) for s in bottom_shapes])


def where(text, needle):
    """``net.prototxt:line:column`` of the first occurrence of ``needle`` in ``text``."""
    before = text[:text.index(needle)]
    return f"net.prototxt:{before.count(chr(10)) + 1}:{len(before) - before.rfind(chr(10))}"


LAYER_AT = "net.prototxt:1:7"  # where every layer_text() message starts
