"""The package's compiled parts: the EKF's covariance arithmetic (``ahrs/_kernel.c``) and the
ROS 2 sink's per-sample message packing (``service/_cdr.c``).

Everything else is in ``pyproject.toml``. Both extensions are optional: where no C compiler
is found the install goes on, :mod:`ahrs.kernel` uses its numpy reference and
:mod:`service.ros2_msgs` packs with ``struct``.
"""

from setuptools import Extension, setup

setup(ext_modules=[
    Extension("ahrs._kernel", ["ahrs/_kernel.c"], optional=True, extra_compile_args=["-O2", "-fno-fast-math"]),
    # no fused multiply-add: the Imu's bytes equal the struct path's to the bit on every CPU
    Extension("service._cdr", ["service/_cdr.c"], optional=True,
              extra_compile_args=["-O2", "-fno-fast-math", "-ffp-contract=off"]),
])
