# The cluster image: Ray (Python 3.11, CUDA) + the img2cadseq package + its job scripts.
# One image for every node (head, 8xA100 workers, CPU data-prep workers), so the driver,
# the Ray Train workers and the Ray Data actors run the same code and the same wheels.
#
#   docker build -t img2cadseq:0.1.0-ray2.61.0 .
#
# Tag it <package version>-ray<Ray version>: Ray refuses to mix versions across a cluster,
# and the `ray` CLI that runs `ray up` / `ray job submit` must have the same version too.
# cluster/aws-8xa100.yaml and cluster/kuberay/*.yaml name this tag (in your registry);
# tests/test_cluster_configs.py checks that they all carry the installed ray.__version__.

# rayproject/ray tags read {Ray version}-{Python}-{platform}; -gpu is the alias of the
# release's default -cuXX build (NVIDIA CUDA base on Ubuntu).
ARG RAY_VERSION=2.61.0
FROM rayproject/ray:${RAY_VERSION}-py311-gpu
ARG RAY_VERSION

# System libraries that the wheels link or dlopen but do not bundle (ldd of the installed
# cadquery-ocp, pymeshlab and vtk wheels):
#   libgl1 libglx-mesa0 libx11-6       OCP (cadquery-ocp), pymeshlab, VTK: libGL.so.1, libX11.so.6
#   libopengl0 libgmp10 libfontconfig1 libfreetype6 libpng16-16    pymeshlab
#   libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1   VTK's headless renders (EGL on Mesa's
#                                      software driver: the renders run on the CPU nodes)
USER root
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
      libgl1 libglx-mesa0 libx11-6 libopengl0 libgmp10 libfontconfig1 libfreetype6 libpng16-16 \
      libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 \
 && rm -rf /var/lib/apt/lists/*
USER ray

# The jobs (jobs/*.py) run from here: the RayJob's entrypoint names this folder's jobs/;
# they import the package that `pip install .` below puts in site-packages.
WORKDIR /home/ray/img2cadseq
COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users img2cadseq ./img2cadseq
COPY --chown=ray:users serve ./serve
COPY --chown=ray:users jobs ./jobs

# `pip install .` reads pyproject.toml. Its ray[data,train,tune,serve]==2.61.0 pin is the
# base image's own version, so pip keeps that Ray and only adds the extras' packages.
# torch: pinned to the version the test suite runs, from PyPI, where the Linux x86_64
# wheel is the CUDA build (it brings its CUDA runtime as nvidia-* wheels; the node needs
# only the driver). The Makefile's CPU wheel is for laptops and CI, never this image.
# boto3: the head's autoscaler launches EC2 workers with it (cluster launcher on AWS).
RUN pip install --no-cache-dir "torch==2.13.0" . boto3 \
 && python -c "import ray, torch, img2cadseq; \
assert ray.__version__ == '${RAY_VERSION}', f'ray {ray.__version__} != ${RAY_VERSION}'; \
print('ray', ray.__version__, 'torch', torch.__version__, 'cuda', torch.version.cuda)"
