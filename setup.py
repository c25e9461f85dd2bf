"""Build of the optional compiled codec (schemas/_ccodec.c); everything else is in pyproject.toml.

The extension is optional: where it cannot be built (no C compiler or Python headers), pbd runs the same
codec in Python (schemas/core.py), only slower."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("schemas._ccodec", ["schemas/_ccodec.c"], optional=True,
                             extra_compile_args=["-O3", "-Wall", "-Wno-missing-braces"])])
