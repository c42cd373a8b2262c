#!/usr/bin/env bash
# A base image for the Dockerfile (its ARG BASE) made from Debian's packages, for machines that
# reach no container registry: Debian 12 minbase (debootstrap) with python3 and python3-venv,
# imported as TAG. Called by tools/image/build.py (`make image`) when the official Python image
# cannot be pulled; the tag names this script's hash, so an image of an older script is never
# reused, and an image already there is kept (a second `make image` skips this).
#   scripts/image_base.sh TAG [ENGINE]     # ENGINE: podman (default) or docker
set -euo pipefail
TAG=${1:?usage: image_base.sh TAG [ENGINE]}
ENGINE=${2:-podman}
SUITE=${SSP_BASE_SUITE:-bookworm}
MIRROR=${SSP_BASE_MIRROR:-http://deb.debian.org/debian}

if "$ENGINE" image inspect "$TAG" >/dev/null 2>&1; then
  echo "image_base: $TAG already there"
  exit 0
fi
command -v debootstrap >/dev/null || { echo "image_base: debootstrap not installed (make image-deps)" >&2; exit 2; }

ROOT=$(mktemp -d /var/tmp/ssp-base.XXXXXX)
trap 'rm -rf "$ROOT"' EXIT
echo "image_base: debootstrap $SUITE from $MIRROR into $ROOT"
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
  "$SUITE" "$ROOT" "$MIRROR" >"$ROOT.log" 2>&1 || {
  tail -30 "$ROOT.log" >&2; rm -f "$ROOT.log"; echo "image_base: debootstrap failed" >&2; exit 1; }
rm -f "$ROOT.log"

# What no container needs: package caches and lists, documentation, locales but C.UTF-8.
rm -rf "$ROOT"/var/cache/apt/* "$ROOT"/var/lib/apt/lists/* "$ROOT"/var/log/* \
       "$ROOT"/usr/share/doc/* "$ROOT"/usr/share/man/* "$ROOT"/usr/share/info/*
find "$ROOT/usr/share/locale" -mindepth 1 -maxdepth 1 ! -name locale.alias -exec rm -rf {} +
# The official image's python: a `python` beside python3.
ln -sf python3 "$ROOT/usr/bin/python"

tar --numeric-owner -C "$ROOT" -c . | "$ENGINE" import \
  --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' - "$TAG" >/dev/null
echo "image_base: $TAG made ($(du -sh --exclude=proc "$ROOT" | cut -f1) unpacked)"
