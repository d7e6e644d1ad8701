#!/usr/bin/env bash
# The project's test command (README): sets up .venv if needed, then runs the whole test suite.
source "$(dirname "$0")/env.sh"
exec python -m pytest "$@"
