"""msfnet-caffe: a Caffe-faithful MSFNet on PyTorch."""
