#!/bin/sh
# The labctl image's entry point: `docker run IMAGE sim paper-exp1-adrc` and
# `docker run IMAGE labctl sim paper-exp1-adrc` run the same command. Every argument goes to
# labctl (a leading "labctl" is dropped); for a shell, use `docker run --entrypoint sh IMAGE`.
# exec: labctl becomes the container's main process and receives SIGTERM/SIGINT from `docker stop`
# and Ctrl-C itself (it exits 143/130 cleanly).
set -eu
if [ "${1:-}" = "labctl" ]; then
    shift
fi
exec labctl "$@"
