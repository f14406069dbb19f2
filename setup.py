"""Builds the processing unit's C kernels (mission/perception/_kernels.c); everything else is in pyproject.toml.

The library is loaded with ctypes (mission/perception/_clib.py), not imported as a Python extension.
``-ffp-contract=off -fno-fast-math`` keep every float operation as written (no FMA, no reordering), so
Algorithm 1 equals the brute-force numpy loop bit for bit on every CPU (GCC contracts a*b + c into FMA by
default on aarch64).
"""
from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

GCC_FLAGS = ["-O3", "-std=c99", "-ffp-contract=off", "-fno-fast-math", "-fno-math-errno", "-fvisibility=hidden", "-g0"]
MSVC_FLAGS = ["/O2", "/fp:precise"]


class BuildKernels(build_ext):
    """Builds ``mission/perception/_kernels.lib<EXT_SUFFIX>``: the dot in the stem keeps module finders
    (pkgutil.walk_packages, importlib) from taking the library for a Python extension module."""

    def get_ext_filename(self, fullname):
        stem = super().get_ext_filename(fullname)            # mission/perception/_kernels.cpython-…so
        head, _, tail = stem.rpartition("_kernels")
        return f"{head}_kernels.lib{tail}"

    def build_extension(self, ext):
        ext.extra_compile_args = MSVC_FLAGS if self.compiler.compiler_type == "msvc" else GCC_FLAGS
        super().build_extension(ext)

    def get_export_symbols(self, ext):  # a plain C library: no PyInit_ symbol to export
        return ext.export_symbols


setup(
    ext_modules=[Extension("mission.perception._kernels", sources=["mission/perception/_kernels.c"])],
    cmdclass={"build_ext": BuildKernels},
)
