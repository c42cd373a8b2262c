"""Your own scene: `ssp scene build SCENE.json` -> a scene bundle the service serves.

A *scene definition* is one JSON file that needs no change to the ETH/UCY dataset files::

    {
      "scene_id": "my-plaza",                      # [a-z0-9_-], the id clients send
      "image_size_wh": [400, 300],                 # the picture the polygons were drawn on
      "frame": {"metres_per_pixel": 0.05, "origin_uv": [0, 300]},
      "window_center": [10.0, 7.5],                # optional, metres
      "polygons": [{"class": "walkable", "points": [[u, v], ...], "note": "the plaza"}, ...]
    }

``frame`` says how the picture relates to the metric world frame of the positions clients
will send with this ``scene_id``, one of:

* ``{"metres_per_pixel": s, "origin_uv": [u0, v0]}``: a top-down plan (a site plan, an
  orthophoto), u to the right = +x, v down = -y, ``(u0, v0)`` the pixel of world (0, 0):
  ``x = s (u - u0)``, ``y = s (v0 - v)``;
* ``{"world_to_image": H}`` or ``{"image_to_world": H}``: a 3 x 3 homography between world
  metres ``[x, y, 1]`` and image pixels ``[u, v, 1]`` (a camera view, as ETH/UCY's
  ``H.txt``; note that ETH's own files map ``[row, col]``, see ``scenes.json``'s ``source``).

``polygons`` use the annotation format of ``annotations/<view>.json`` (docs/scenes.md: the five
classes, pixel centres at integer coordinates, obstacles clear walkable / sidewalk / drivable),
or ``"annotation": "file.json"`` names such a file (relative to the definition). The bundle's
window is the 25.6 m square centred on ``window_center``, default the centre of the polygons'
world extent (to 0.1 m).
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ssp.core.errors import UserError
from ssp.core.geometry import DEFAULT_SPEC, Window
from ssp.data.semantics import (
    CLASSES,
    SCENE_FILE,
    SceneBundle,
    project_world_to_image,
    rasterize_annotation,
    render_map_png,
    save_scene_bundle,
    validate_annotation,
)

log = logging.getLogger(__name__)

SCENE_ID = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
CUSTOM_VIEW = "custom"  # the bundle's ``view``: not one of the ETH/UCY camera views


def world_to_image_of(frame: dict[str, Any]) -> np.ndarray:
    """The 3 x 3 world metres -> image pixels homography of a definition's ``frame``."""
    if "metres_per_pixel" in frame:
        s = float(frame["metres_per_pixel"])
        u0, v0 = (float(c) for c in frame.get("origin_uv", (0.0, 0.0)))
        if not s > 0:
            raise UserError(f"frame.metres_per_pixel must be > 0, got {s}")
        return np.array([[1 / s, 0.0, u0], [0.0, -1 / s, v0], [0.0, 0.0, 1.0]])
    for key, invert in (("world_to_image", False), ("image_to_world", True)):
        if key in frame:
            h = np.asarray(frame[key], dtype=np.float64)
            if h.shape != (3, 3) or not np.isfinite(h).all() or abs(np.linalg.det(h)) < 1e-12:
                raise UserError(f"frame.{key} must be an invertible 3 x 3 matrix")
            return np.linalg.inv(h) if invert else h
    raise UserError("frame needs metres_per_pixel (+ origin_uv), world_to_image or "
                    "image_to_world")


def load_definition(path: str | Path) -> dict[str, Any]:
    """Read and check a scene definition; ``annotation`` files are read into it."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not JSON ({e})") from None
    if "annotation" in d:
        ann = json.loads((path.parent / d["annotation"]).read_text())
        d = {**ann, **{k: v for k, v in d.items() if k != "annotation"}}
    sid = str(d.get("scene_id", ""))
    if not SCENE_ID.match(sid):
        raise UserError(f"{path}: scene_id {sid!r} must be 1-64 of a-z 0-9 _ - "
                        "(starting with a letter or digit)")
    d.setdefault("classes", list(CLASSES))
    try:
        validate_annotation(d)
    except ValueError as e:
        raise UserError(f"{path}: {e}") from None
    if "frame" not in d:
        raise UserError(f"{path}: needs a frame (see `ssp scene build --help`)")
    return d


def default_center(d: dict[str, Any], world_to_image: np.ndarray) -> np.ndarray:
    """Centre (metres, to 0.1 m) of the world extent of every polygon vertex."""
    uv = np.concatenate([np.asarray(p["points"], np.float64) for p in d["polygons"]])
    xy = project_world_to_image(uv, np.linalg.inv(world_to_image))
    xy = xy[np.isfinite(xy).all(-1)]
    if not len(xy):
        raise UserError("no polygon vertex maps to the world: give window_center")
    c = (xy.min(0) + xy.max(0)) / 2
    return np.round(c / DEFAULT_SPEC.resolution) * DEFAULT_SPEC.resolution


def build_bundle(d: dict[str, Any], source: str | None = None) -> SceneBundle:
    """The bundle of a checked definition: polygons rasterised into the window."""
    hmat = world_to_image_of(d["frame"])
    center = np.asarray(d["window_center"], np.float64) if "window_center" in d \
        else default_center(d, hmat)
    window = Window.centered(center, DEFAULT_SPEC)
    mask = rasterize_annotation(d, None, window, world_to_image=hmat)
    return SceneBundle(scene_id=d["scene_id"], view=CUSTOM_VIEW, window=window,
                       classes=list(CLASSES), mask=mask, annotation=source,
                       extra={"frame": d["frame"], "world_to_image": hmat.tolist()})


def build(definition: str | Path, store: str | Path, force: bool = False
          ) -> tuple[SceneBundle, Path]:
    """Write ``<store>/scenes/<scene_id>/`` from a definition file; refuses to replace an
    existing bundle unless ``force``. Returns the bundle and its directory."""
    d = load_definition(definition)
    out = Path(store) / "scenes" / d["scene_id"]
    if (out / SCENE_FILE).exists() and not force:
        raise UserError(f"{out} already holds scene {d['scene_id']!r}; pass --force to "
                        "replace it")
    bundle = build_bundle(d, str(definition))
    return bundle, save_scene_bundle(bundle, out)


def _run_build(args: argparse.Namespace) -> int:
    bundle, out = build(args.definition, args.store, args.force)
    if args.map:
        Path(args.map).write_bytes(render_map_png(bundle))
    shares = {c: round(v, 4) for c, v in bundle.class_shares().items()}
    print(json.dumps({"scene_id": bundle.scene_id, "path": str(out),
                      "window": bundle.window.to_dict(), "class_shares": shares}, indent=1))
    if not bundle.mask.any():
        print("ssp: warning: the scene's window holds no class: check frame and "
              "window_center", file=sys.stderr)
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("scene", help="scene maps: build a bundle from your own definition",
                       description=__doc__.split("\n\n")[0])
    ssub = p.add_subparsers(dest="scene_command", metavar="ACTION", required=True)
    b = ssub.add_parser("build", help="SCENE.json -> <store>/scenes/<scene_id>/",
                        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("definition", help="scene definition JSON (see above)")
    b.add_argument("--store", default="model_store", help="model store (default model_store)")
    b.add_argument("--force", action="store_true", help="replace an existing bundle")
    b.add_argument("--map", default=None, metavar="PNG",
                   help="also write the rendered map (as GET /v1/scenes/{id}/map.png)")
    b.set_defaults(func=_run_build)
