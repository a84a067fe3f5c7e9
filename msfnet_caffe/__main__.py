"""``python -m msfnet_caffe ...``: the ``msfnet-caffe`` command line (:mod:`msfnet_caffe.cli.command_line`)."""
import sys

from msfnet_caffe.cli.command_line import main

if __name__ == "__main__":
    sys.exit(main())
