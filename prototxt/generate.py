"""Writes the network prototxt files of this directory from msfnet_caffe/models.py (same as
``python -m msfnet_caffe.models``)."""
import sys

from msfnet_caffe.models import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
