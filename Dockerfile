# labctl daemon image: a venv with `pip install .` (plus LABCTL_EXTRAS), run as a non-root user.
# Build: docker build -t labctl .                                  (context: see .dockerignore)
#        docker build --build-arg LABCTL_EXTRAS=mocap -t labctl .  (motion capture; x86_64, macOS arm64 hosts)
# Run:   docker run --rm -it labctl sim paper-exp1-adrc     (or: docker run --rm -it labctl labctl sim ...)
#        docker run --rm -it -v "$PWD/sessions:/work/sessions" labctl run paper-exp1-adrc --virtual
# For real robots, pass the serial device (--device /dev/rfcomm0: the user is in group dialout) and,
# for SCHED_FIFO ticks, --cap-add SYS_NICE; Zenoh needs the lab network (--network host).
# A shell: docker run --rm -it --entrypoint sh labctl
FROM python:3.11-slim

ARG LABCTL_EXTRAS=""

RUN apt-get update \
    && apt-get install -y --no-install-recommends socat \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/labctl
COPY pyproject.toml README.md ./
COPY labctl ./labctl
COPY drivers ./drivers
COPY profiles ./profiles
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir --upgrade pip \
    && /opt/venv/bin/pip install --no-cache-dir ."${LABCTL_EXTRAS:+[$LABCTL_EXTRAS]}"
COPY scripts/docker-entrypoint.sh /usr/local/bin/labctl-entrypoint

RUN chmod 0755 /usr/local/bin/labctl-entrypoint \
    && useradd --create-home --uid 1000 --groups dialout labctl \
    && mkdir -p /work/sessions \
    && chown -R labctl:labctl /work
ENV PATH="/opt/venv/bin:$PATH" \
    RERUN_ANALYTICS=0 \
    PYTHONUNBUFFERED=1
USER labctl
WORKDIR /work
ENTRYPOINT ["labctl-entrypoint"]
CMD ["sim", "paper-exp1-adrc"]
