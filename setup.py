"""Build hook: the optional compiled reader (`socnav_stream.features._reader`); everything else is in pyproject.toml.

The extension is optional: without a C compiler the install still succeeds and `features.fast` uses its
msgspec tier alone (same results, slower)."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("socnav_stream.features._reader", ["socnav_stream/features/_reader.c"],
                             optional=True, extra_compile_args=["-O2", "-Wall", "-Wextra", "-std=c11"])])
