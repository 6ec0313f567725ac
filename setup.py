"""Build of grabdata's optional C kernels (everything else is in pyproject.toml).

Each kernel is one self-contained C file next to the Python module that uses
it, written against Python's C API and buffer protocol only (no numpy headers
at build time). They are optional: where no C compiler is found the install
still succeeds and grabdata runs the numpy implementations, which stay the
reference the kernels are tested against (same bytes). CI sets
GRABDATA_REQUIRE_NATIVE=1 so that a kernel that failed to build fails a test.

-ffp-contract=off: no fused multiply-adds, so that float results are the
same bits as numpy's separate multiply and add, on every compiler.
"""

from setuptools import Extension, setup

FLAGS = ["-O3", "-ffp-contract=off", "-fno-strict-aliasing", "-std=c99"]

KERNELS = [
    # C3D point block → metres, residuals, camera masks, in one pass (grabdata/io/c3d.py)
    ("grabdata.io._c3d_kernel", "grabdata/io/_c3d_kernel.c"),
    # MCAP point-cloud message records of a chunk, packed in one pass (grabdata/io/mcap.py)
    ("grabdata.io._mcap_kernel", "grabdata/io/_mcap_kernel.c"),
]

setup(ext_modules=[Extension(name, [src], optional=True, extra_compile_args=FLAGS) for name, src in KERNELS])
