# syntax=docker/dockerfile:1
# The training image: data generation, training, evaluation and export on CPU (`dtpro data make`,
# `dtpro train`, `dtpro eval`, `dtpro export`), and the clients (`dtpro drive`, `dtpro
# loadtest`). Work happens in /work: mount it to keep datasets, runs and exported bundles.
#
#   docker build -f docker/train.Dockerfile -t dtpro-train .          # from the repository root
#   docker run --rm -v "$PWD:/work" dtpro-train data make maze2d-umaze-dense
#   docker run --rm -v "$PWD:/work" dtpro-train train --dataset maze2d-umaze-dense
#   docker run --rm -v "$PWD:/work" dtpro-train data make hopper-medium    # reads /work/behaviour_policies/
#
# PYTHON_IMAGE is the base: python:3.11-slim from a registry, or the Debian base image that
# docker/build.sh makes with debootstrap where there is none (docker/build.sh builds both ways).
ARG PYTHON_IMAGE=python:3.11-slim
FROM ${PYTHON_IMAGE}
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:$PATH
# a venv: Debian's own python refuses system-wide pip installs (PEP 668), and the slim image's does not mind
RUN python -m venv /opt/venv

# torch is pinned EXACTLY in pyproject (the `train` extra: torch==2.13.0). On PyPI the Linux wheel of
# a torch release is the CUDA build, which pulls several GB of nvidia-* wheels this CPU project never
# uses; PyTorch's CPU index has the same release as 2.13.0+cpu. So torch comes first, from there; the
# project's install then finds torch==2.13.0 satisfied (a local version label such as +cpu matches a
# plain ==2.13.0 pin) and leaves it alone. Change the pin in pyproject and here together.
# docker/build.sh on a machine whose pip finds the CPU wheel locally (find-links, a mirror) mounts that
# pip configuration into the build, so pip takes the same wheel from there; it is the CPU build either
# way, and the check after the project install fails the build on anything else.
ARG TORCH_VERSION=2.13.0
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch==${TORCH_VERSION}"

WORKDIR /opt/dtpro/src
COPY pyproject.toml README.md constraints.txt ./
COPY dtpro_cli/ dtpro_cli/
COPY dtpro_core/ dtpro_core/
COPY serving/ serving/
COPY clients/ clients/
COPY training/ training/
# train (torch, onnx, data and env) + serve (the HTTP clients that `dtpro drive` uses) + behaviour
# (stable-baselines3, for `dtpro data behaviour`), with the dependency set the tests passed with
# (constraints.txt; it pins torch==2.13.0, which the +cpu build above satisfies)
RUN pip install --no-cache-dir -c constraints.txt ".[train,serve,behaviour]" \
 && python -c "import torch, sys; v = torch.__version__; sys.exit(0 if v.split('+')[0] == '${TORCH_VERSION}' and not torch.version.cuda else 'unexpected torch ' + v)"

RUN useradd --uid 10001 --user-group --create-home --shell /usr/sbin/nologin dtpro \
 && mkdir -p /work && chown dtpro:dtpro /work
USER 10001:10001
WORKDIR /work
ENTRYPOINT ["dtpro"]
CMD ["--help"]
