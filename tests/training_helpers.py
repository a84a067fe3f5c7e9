"""What the training tests share: a StereoData-fed net whose data layer loads in worker processes, and the tiny
synthetic set it reads."""
from __future__ import annotations

from msfnet_caffe.data.synthetic import generate

# The net; format it with root= (the synthetic set) and workers= (its StereoData's num_workers).
STEREO_NET = """name: "tiny_stereo"
layer {{ name: "data" type: "StereoData" top: "left" top: "right" top: "disp"
  stereo_data_param {{ dataset: SYNTHETIC root: "{root}" batch_size: 1 crop_height: 32 crop_width: 64
                      shuffle: true seed: 5 num_workers: {workers} }} }}
layer {{ name: "scale" type: "Power" bottom: "left" top: "left_s" power_param {{ scale: 0.00392157 }} }}
layer {{ name: "ignore" type: "Silence" bottom: "right" }}
layer {{ name: "conv" type: "Convolution" bottom: "left_s" top: "pred"
  convolution_param {{ num_output: 1 kernel_size: 3 pad: 1 weight_filler {{ type: "msra" }} }} }}
layer {{ name: "loss" type: "L1Loss" bottom: "pred" bottom: "disp" top: "loss"
  l1_loss_param {{ normalize_by_num_entries: true }} }}
"""


def make_synthetic_set(root) -> None:
    """The 4 training and 1 test frames of 64 x 128 that STEREO_NET reads."""
    generate(root, train=4, test=1, height=64, width=128, seed=2, workers=1)
