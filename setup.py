"""The package's one compiled part: the EKF's covariance arithmetic (``ahrs/_kernel.c``).

Everything else is in ``pyproject.toml``. The extension is optional: where no C compiler
is found the install goes on and :mod:`ahrs.kernel` uses its numpy reference.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("ahrs._kernel", ["ahrs/_kernel.c"], optional=True,
                             extra_compile_args=["-O2", "-fno-fast-math"])])
