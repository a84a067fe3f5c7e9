"""Builds msfnet-caffe's C++ CPU operators as the extension msfnet_caffe._C.

Install the pinned torch first, then this package without build isolation so
the build compiles against that torch:

    pip install torch==2.13.0
    pip install --no-build-isolation -e .
"""
import glob
import os

from setuptools import find_packages, setup
from torch.utils.cpp_extension import BuildExtension, CppExtension

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCES = sorted(glob.glob(os.path.join("csrc", "*.cpp")))

setup(
    name="msfnet-caffe",
    version="0.1.0",
    description="A Caffe-faithful reimplementation of MSFNet (ACML 2018) on PyTorch",
    packages=find_packages(include=["msfnet_caffe", "msfnet_caffe.*"]),
    python_requires=">=3.10",
    install_requires=["torch>=2.4", "numpy"],
    extras_require={"test": ["pytest"]},
    ext_modules=[
        CppExtension(
            "msfnet_caffe._C",
            SOURCES,
            include_dirs=[os.path.join(HERE, "csrc")],
            extra_compile_args={"cxx": ["-O3", "-Wall"]},
        )
    ],
    cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)},
    zip_safe=False,
)
