from pathlib import Path

from setuptools import find_packages, setup

# The exact versions live in constraints.txt (installed with `pip install -c constraints.txt`);
# here only what the package needs, so that it can sit in other environments too.
setup(
    name="dglmapsparse",
    version="0.1.0",
    description="Long-term visual map sparsification with a heterogeneous GNN (DGL), on kapture maps",
    long_description=Path(__file__).with_name("README.md").read_text(),
    long_description_content_type="text/markdown",
    license="MIT",
    python_requires=">=3.10,<3.12",
    packages=find_packages(include=["dglmapsparse", "dglmapsparse.*"]),
    install_requires=[
        "torch>=2.0,<=2.2.1",  # DGL 2.1.0 ships its C++ libraries for torch 2.0.0 ... 2.2.1 only
        "dgl==2.1.0",
        "torchdata>=0.7,<0.8",  # dgl 2.1 imports torchdata.datapipes
        "pydantic>=2",
        "pandas<2.3",
        "numpy<1.24",  # kapture-localization 1.1.10 uses np.float
        "scipy",
        "matplotlib",
        "kapture==1.1.10",  # 1.1.12 drops the .py suffix kapture-localization calls
        "kapture-localization==1.1.10",
        "pycolmap==3.10.0",
        "poselib==2.0.5",  # the fast localizer's --ransac poselib, tested with this release's Python API
        "PuLP>=3",
        "highspy",
        "scikit-learn",  # probes and metrics (the user listed it)
        "tqdm",
        "pyyaml",
        "dask[distributed]",  # run_experiment.py --jobs / --scheduler: the per-slice stages on a Dask cluster
    ],
    extras_require={"test": ["pytest", "pytest-xdist", "hypothesis==6.151.9"]},  # xdist: both cores; hypothesis: test_fuzz.py
    entry_points={"console_scripts": ["dglmapsparse=dglmapsparse.cli:main"]},
)
