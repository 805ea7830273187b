# labctl daemon image. Mirrors the README install: a venv with `pip install .`.
# Build: docker build -t labctl .    Run: docker run --rm -it labctl run paper-exp1-adrc
# For real robots, pass the serial device (--device /dev/rfcomm0) and, for SCHED_FIFO
# ticks, --cap-add SYS_NICE; Zenoh needs the lab network (--network host).
FROM python:3.11-slim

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
    && /opt/venv/bin/pip install --no-cache-dir .
ENV PATH="/opt/venv/bin:$PATH" \
    RERUN_ANALYTICS=0 \
    PYTHONUNBUFFERED=1
WORKDIR /work
ENTRYPOINT ["labctl"]
CMD ["sim", "paper-exp1-adrc"]
