#!/usr/bin/env bash
# The main job (README): sets up .venv if needed, then runs the pipeline on the built-in `demo` catalog.
source "$(dirname "$0")/env.sh"
exec shapeflow run demo "$@"
