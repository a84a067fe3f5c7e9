"""Caffe's layers on PyTorch. So far: the caffe.proto messages shared by layers and the Net (``common``) and
Caffe's weight fillers (``fillers``). The layer registry and the layers come with the Net."""
