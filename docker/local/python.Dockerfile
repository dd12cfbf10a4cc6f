# An equivalent of python:3.11-slim for machines without a container registry, built by
# docker/images.sh on top of its debootstrapped Debian bookworm (BASE). Debian's Python 3.11
# with pip, `python` on PATH, and pip allowed to install into the system (as in the official
# image, which has no PEP 668 marker).
ARG BASE=rewire-local/debian:bookworm-slim
FROM ${BASE}
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-pip python-is-python3 \
    && rm -f /usr/lib/python3.*/EXTERNALLY-MANAGED \
    && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin \
    && python --version && pip --version
CMD ["python3"]
