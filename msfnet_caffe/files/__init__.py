"""Caffe's files and how they are written: ``.caffemodel`` / ``.solverstate`` bytes (:mod:`.caffemodel`, over the
protobuf wire format of :mod:`.protobuf_wire`) and the atomic writes every file of the project goes through
(:mod:`.atomic`). Weights in and out of a Net by layer name are :mod:`msfnet_caffe.net_io`, beside the Net."""
