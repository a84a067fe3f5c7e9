"""Builds msfnet-caffe's C++ CPU operators as the extension msfnet_caffe._C.

Install the pinned torch first, then this package without build isolation so
the build compiles against that torch:

    pip install torch==2.13.0
    pip install --no-build-isolation -e .
"""
import glob
import os
import sys

import torch
from setuptools import find_packages, setup
from torch.utils.cpp_extension import BuildExtension, CppExtension

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCES = sorted(glob.glob(os.path.join("csrc", "*.cpp")))

# With torch's OpenMP backend, at::parallel_for expands to an OpenMP pragma
# inside our own translation units: without -fopenmp the kernels would run on
# one thread whatever torch.set_num_threads says. The libgomp this links to is
# the one torch already loaded (same soname), so torch's thread count governs.
OPENMP_FLAGS = ["-fopenmp"] if torch.backends.openmp.is_available() and sys.platform.startswith("linux") else []

setup(
    name="msfnet-caffe",
    version="0.1.0",
    description="A Caffe-faithful reimplementation of MSFNet (ACML 2018) on PyTorch",
    packages=find_packages(include=["msfnet_caffe", "msfnet_caffe.*"]),
    python_requires=">=3.10",
    install_requires=["torch>=2.4", "numpy", "opencv-python-headless"],
    extras_require={"test": ["pytest", "matplotlib"], "plot": ["matplotlib"]},
    ext_modules=[
        CppExtension(
            "msfnet_caffe._C",
            SOURCES,
            include_dirs=[os.path.join(HERE, "csrc")],
            extra_compile_args={"cxx": ["-O3", "-Wall"] + OPENMP_FLAGS},
            extra_link_args=OPENMP_FLAGS,
        )
    ],
    cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)},
    entry_points={"console_scripts": ["msfnet-caffe = msfnet_caffe.cli.command_line:main"]},
    zip_safe=False,
)
