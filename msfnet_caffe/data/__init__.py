"""Stereo data: file formats (:mod:`.formats`), datasets (:mod:`.datasets`: Scene Flow FlyingThings3D, KITTI 2015,
the synthetic set), the deterministic choices of order and crops (:mod:`.sampling`), resumable batches from
worker processes (:mod:`.stream`), the CRL filter and the KITTI split (:mod:`.lists`), and the synthetic
generator (:mod:`.synthetic`, imported on its own).

The one-off jobs are the commands ``msfnet-caffe crl-filter|kitti-split|synthetic ...``
(:mod:`msfnet_caffe.cli.command_line`); this package does not import the command line.
"""
from .datasets import KITTI2015, TARGETS, FlyingThings3D, SampleFiles, StereoDataset, SyntheticStereo
from .formats import (
    DataError,
    read_image,
    read_kitti_disparity,
    read_label_png,
    read_list_file,
    read_pfm,
    write_image,
    write_kitti_disparity,
    write_label_png,
    write_list_file,
    write_pfm,
)
from .lists import crl_filter, crl_keeps, kitti2015_split, write_crl_list, write_kitti2015_split
from .sampling import centre_origin, crop_origin, epoch_order
from .stream import StereoBatches, StereoStream

__all__ = ["KITTI2015", "TARGETS", "DataError", "FlyingThings3D", "SampleFiles", "StereoBatches", "StereoDataset",
           "StereoStream", "SyntheticStereo", "centre_origin", "crl_filter", "crl_keeps", "crop_origin",
           "epoch_order", "kitti2015_split", "read_image", "read_kitti_disparity", "read_label_png",
           "read_list_file", "read_pfm", "write_crl_list", "write_image", "write_kitti2015_split",
           "write_kitti_disparity", "write_label_png", "write_list_file", "write_pfm"]
