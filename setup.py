"""Python packaging of gear_vibration (pip install -e .); colcon builds it via CMakeLists.txt."""

from setuptools import find_packages, setup

setup(
    name="gear_vibration",
    version="0.1.0",
    description="Spur gear pair vibration: 10-DOF model, design studies and a ROS 2 digital twin",
    packages=find_packages(include=["gear_vibration", "gear_vibration.*"]),
    package_data={"gear_vibration": ["py.typed"]},
    python_requires=">=3.11",
    install_requires=[
        "numpy", "numba", "scipy", "PyYAML", "pydantic>=2", "Pint", "matplotlib", "tqdm",
        "pandas", "pyarrow", "dask", "distributed", "mcap", "mcap-ros2-support", "rosbags", "rerun-sdk", "psutil",
    ],
    entry_points={"console_scripts": ["gear-vibration = gear_vibration.cli:main"]},
)
