"""Scene semantics: five-class multi-label maps of the ETH/UCY views and their scene bundles.

The paper (SSP, section "Semantic Context") annotates every scene with five classes, each pixel
possibly carrying several of them. Our classes, in this fixed order (channel id = index):

====  ================  ===============================================================
 id   name              meaning
====  ================  ===============================================================
 0    ``walkable``      ground pedestrians can walk on: pavement, plazas, sidewalks,
                        lawns open to walking
 1    ``vegetation``    grass, bushes, trees, flower beds (a lawn may also be walkable)
 2    ``drivable``      roads, tram tracks, car lanes: where vehicles drive
 3    ``non_drivable``  static obstacles and structures nobody drives or walks on:
                        buildings, walls, railings, benches, planters, kiosks
 4    ``sidewalk``      paved ground reserved for pedestrians: sidewalks, footpaths,
                        pedestrian plazas (always also walkable)
====  ================  ===============================================================

Annotations are polygons in reference-image pixels (``annotations/<view>.json``, see
:func:`load_annotation`). A ``non_drivable`` polygon clears ``walkable``, ``sidewalk`` and
``drivable`` under it (obstacles win); the other classes simply overlap. Image pixel
convention: integer coordinates are pixel *centres* (OpenCV's; ``cv2.fillPoly`` fills pixel
``(c, r)`` when its centre is inside). Polygons may extend a little outside the frame where the
trajectories clearly continue on the same ground.

A scene mask is ``uint8 [5, 256, 256]`` in {0, 1}, indexed ``[class, row=v, col=u]`` of the view's
world window (:func:`ssp.data.ethucy.view_window`): rows along +y world, columns along +x world,
like
the occupancy rasters. Pixels whose centre projects outside every polygon (in particular outside
the video frame) are 0 in every class: unknown, not "free".

A scene bundle is a directory ``<store>/scenes/<scene_id>/`` holding ``scene.json`` and
``mask.png``: the mask packed into one 8-bit grey PNG, bit ``c`` of a pixel = class ``c``, rows in
array order (row 0 = the window's lowest y, so the PNG looks upside down in a viewer; use
:func:`render_map_png` for a human-oriented picture).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ssp.core.constants import CLASSES, N_CLASSES
from ssp.core.geometry import Window
from ssp.data.ethucy import REPO_ROOT, load_scenes

log = logging.getLogger(__name__)

SCENE_FORMAT = 1
MASK_FILE = "mask.png"
SCENE_FILE = "scene.json"

#: Display colours (RGB) of the classes in :func:`render_map_png` and the previews.
CLASS_COLORS_RGB: dict[str, tuple[int, int, int]] = {
    "walkable": (230, 200, 120),
    "vegetation": (40, 170, 60),
    "drivable": (90, 90, 200),
    "non_drivable": (210, 50, 50),
    "sidewalk": (80, 200, 230),
}


# --- Annotations ------------------------------------------------------------------------------

def validate_annotation(annotation: dict[str, Any]) -> None:
    """Raise ``ValueError`` if an annotation dict is malformed (classes, polygons, vertices)."""
    classes = list(annotation.get("classes", []))
    if classes != list(CLASSES):
        raise ValueError(f"annotation classes must be {list(CLASSES)}, got {classes}")
    size = annotation.get("image_size_wh")
    if not (isinstance(size, list | tuple) and len(size) == 2 and min(size) > 0):
        raise ValueError(f"bad image_size_wh {size!r}")
    for i, poly in enumerate(annotation.get("polygons", [])):
        if poly.get("class") not in CLASSES:
            raise ValueError(f"polygon {i}: unknown class {poly.get('class')!r}")
        pts = np.asarray(poly.get("points", []), dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.isfinite(pts).all():
            raise ValueError(f"polygon {i} ({poly.get('note', '')!r}): need >= 3 [u, v] points")


def load_annotation(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate ``annotations/<view>.json``.

    Format: ``{"view", "image", "image_size_wh": [w, h], "classes": CLASSES,
    "polygons": [{"class", "points": [[u, v], ...], "note"}, ...]}`` with ``(u, v)`` in
    reference-image pixels (u right, v down).
    """
    ann = json.loads(Path(path).read_text())
    validate_annotation(ann)
    return ann


def annotation_canvas_masks(annotation: dict[str, Any]) -> tuple[np.ndarray, tuple[int, int]]:
    """Fill the polygons into masks on a canvas covering the image and every polygon.

    Polygons may reach outside the frame (a walkway the trajectories clearly continue on);
    the canvas grows to hold them. Vertices are rounded to 1/16 px (``cv2.fillPoly`` with
    ``shift=4``). Obstacles win: pixels covered by a ``non_drivable`` polygon are cleared from
    ``walkable``, ``sidewalk`` and ``drivable`` (so a planter drawn on a plaza need not be cut
    out of the plaza polygon).

    Returns:
        ``(masks, (ox, oy))``: ``uint8 [5, H', W']`` in {0, 1}, where canvas pixel ``[r, c]`` is
        image pixel ``(u, v) = (c + ox, r + oy)``; ``ox, oy <= 0``.
    """
    validate_annotation(annotation)
    w, h = (int(s) for s in annotation["image_size_wh"])
    polys = [(CLASSES.index(p["class"]), np.asarray(p["points"], dtype=np.float64))
             for p in annotation["polygons"]]
    lo = np.array([0.0, 0.0])
    hi = np.array([w - 1.0, h - 1.0])
    for _, pts in polys:
        lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
    if (lo < -max(w, h)).any() or (hi > 2 * max(w, h)).any():
        raise ValueError("polygon vertices reach more than one image size outside the frame")
    ox, oy = int(np.floor(lo[0])), int(np.floor(lo[1]))
    cw, ch = int(np.ceil(hi[0])) - ox + 1, int(np.ceil(hi[1])) - oy + 1
    masks = np.zeros((N_CLASSES, ch, cw), dtype=np.uint8)
    for c, pts in polys:
        q = np.round((pts - [ox, oy]) * 16).astype(np.int32)
        layer = np.ascontiguousarray(masks[c])
        cv2.fillPoly(layer, [q.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=4)
        masks[c] = layer
    obstacle = masks[CLASSES.index("non_drivable")] != 0
    for name in ("walkable", "sidewalk", "drivable"):
        masks[CLASSES.index(name)][obstacle] = 0
    return masks, (ox, oy)


def annotation_image_masks(annotation: dict[str, Any]) -> np.ndarray:
    """The polygons filled on the image itself: ``uint8 [5, h, w]`` in {0, 1}.

    Same rules as :func:`annotation_canvas_masks`, cropped to the frame.
    """
    masks, (ox, oy) = annotation_canvas_masks(annotation)
    w, h = (int(s) for s in annotation["image_size_wh"])
    return np.ascontiguousarray(masks[:, -oy:-oy + h, -ox:-ox + w])


def _view_transform(view: str, data_root: str | os.PathLike[str] | None) -> np.ndarray:
    root = Path(data_root) if data_root is not None else None
    return np.asarray(load_scenes(root)["views"][view]["world_to_image"], dtype=np.float64)


def window_pixel_centres_world(window: Window) -> np.ndarray:
    """``[size, size, 2]`` world metres of the window's pixel centres, indexed ``[row, col]``."""
    n = window.spec.size
    jj, ii = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5, indexing="ij")
    return window.pixel_to_world(np.stack([ii, jj], axis=-1))


def project_world_to_image(xy: np.ndarray, world_to_image: np.ndarray) -> np.ndarray:
    """``[..., 2]`` metres -> ``[..., 2]`` image pixels through a 3x3 homography.

    Points behind the camera (``w <= 0``) come out NaN.
    """
    xy = np.asarray(xy, dtype=np.float64)
    hmat = np.asarray(world_to_image, dtype=np.float64)
    p = xy @ hmat[:, :2].T + hmat[:, 2]
    w = p[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.where(w > 1e-12, p[..., :2] / w, np.nan)
    return uv


def rasterize_annotation(annotation: dict[str, Any], view: str | None, window: Window,
                         world_to_image: np.ndarray | None = None,
                         data_root: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Rasterise an image-space annotation into a world window.

    Each window pixel centre is mapped through ``world_to_image`` (from ``scenes.json`` of
    ``view`` unless given) and looks up the nearest image pixel (``round(u), round(v)``) of the
    filled polygon masks (:func:`annotation_canvas_masks`); centres projecting behind the camera,
    or outside both the frame and every polygon, get 0.

    Args:
        annotation: a dict in the format of :func:`load_annotation`.
        view: camera view name; only used to fetch ``world_to_image`` when it is not given.
        window: the world window (usually ``view_window(view)``).
        world_to_image: optional 3x3 matrix, ``[x, y, 1]`` metres -> ``[u, v, w]``.
        data_root: ETH/UCY directory for ``scenes.json`` (default:
        :func:`ssp.data.ethucy.data_dir`).

    Returns:
        ``uint8 [5, size, size]`` in {0, 1}, indexed ``[class, row=v, col=u]``.
    """
    if world_to_image is None:
        if view is None:
            raise ValueError("need view or world_to_image")
        world_to_image = _view_transform(view, data_root)
    masks, (ox, oy) = annotation_canvas_masks(annotation)
    _, h, w = masks.shape
    uv = project_world_to_image(window_pixel_centres_world(window), world_to_image)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(uv).all(-1)
        col = np.where(ok, np.floor(uv[..., 0] + 0.5), ox - 1).astype(np.int64) - ox
        row = np.where(ok, np.floor(uv[..., 1] + 0.5), oy - 1).astype(np.int64) - oy
    ok &= (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.zeros((N_CLASSES, window.spec.size, window.spec.size), dtype=np.uint8)
    out[:, ok] = masks[:, row[ok], col[ok]]
    return out


def labels_at(mask: np.ndarray, window: Window, xy: np.ndarray) -> np.ndarray:
    """The classes under world points: ``[N, 2]`` metres -> ``bool [N, C]``.

    Each point takes the window pixel that contains it (``floor`` of its pixel coords, as the
    occupancy rasteriser does); points outside the window (or NaN) have no class.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    mask = np.asarray(mask)
    size = mask.shape[-1]
    with np.errstate(invalid="ignore"):
        px = np.floor(window.world_to_pixel(xy))
        ok = np.isfinite(px).all(-1) & (px >= 0).all(-1) & (px < size).all(-1)
    out = np.zeros((len(xy), mask.shape[0]), dtype=bool)
    ij = px[ok].astype(np.int64)
    out[ok] = mask[:, ij[:, 1], ij[:, 0]].T != 0
    return out


# --- Scene bundles ----------------------------------------------------------------------------

def pack_mask(mask: np.ndarray) -> np.ndarray:
    """``[C<=8, H, W]`` {0,1} -> ``uint8 [H, W]`` with bit ``c`` = class ``c``."""
    mask = np.asarray(mask)
    if mask.ndim != 3 or mask.shape[0] > 8:
        raise ValueError(f"mask must be [C<=8, H, W], got {mask.shape}")
    bits = (mask != 0).astype(np.uint8) << np.arange(mask.shape[0], dtype=np.uint8)[:, None, None]
    return np.bitwise_or.reduce(bits, axis=0).astype(np.uint8)


def unpack_mask(packed: np.ndarray, n_classes: int = N_CLASSES) -> np.ndarray:
    """Inverse of :func:`pack_mask`: ``uint8 [H, W]`` -> ``uint8 [n_classes, H, W]``."""
    packed = np.asarray(packed, dtype=np.uint8)
    shifts = np.arange(n_classes, dtype=np.uint8)[:, None, None]
    return ((packed[None] >> shifts) & 1).astype(np.uint8)


def mask_sha256(mask: np.ndarray) -> str:
    """sha256 hex of the C-order bytes of the ``uint8 [5, H, W]`` {0,1} mask."""
    return hashlib.sha256(np.ascontiguousarray(mask, dtype=np.uint8).tobytes()).hexdigest()


@dataclass
class SceneBundle:
    """One scene map: where it sits in the world and its 5-class mask.

    Attributes:
        scene_id: id used by the service (``/v1/scenes``, ``scene_id`` in ``/predict``).
        view: ETH/UCY camera view (eth, hotel, zara, students).
        window: world placement of the mask (256x256 px at 0.1 m).
        classes: class names, the channel order of ``mask``.
        mask: ``uint8 [5, 256, 256]`` in {0, 1}, ``[class, row=v (+y), col=u (+x)]``.
        preview: path (repo-relative or absolute) of the preview PNG, or None.
        annotation: path of the source annotation file, or None.
    """

    scene_id: str
    view: str
    window: Window
    classes: list[str]
    mask: np.ndarray
    preview: str | None = None
    annotation: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        m = np.asarray(self.mask)
        size = self.window.spec.size
        if m.shape != (len(self.classes), size, size):
            raise ValueError(f"mask shape {m.shape} != ({len(self.classes)}, {size}, {size})")
        self.mask = np.ascontiguousarray(m, dtype=np.uint8)

    @property
    def sha256(self) -> str:
        return mask_sha256(self.mask)

    def class_shares(self) -> dict[str, float]:
        """Fraction of window pixels carrying each class."""
        return {c: float(self.mask[i].mean()) for i, c in enumerate(self.classes)}

    def to_json_dict(self) -> dict[str, Any]:
        """The ``scene.json`` content (also what ``GET /v1/scenes`` can list)."""
        return {
            "format": SCENE_FORMAT,
            "scene_id": self.scene_id,
            "view": self.view,
            "window": self.window.to_dict(),
            "classes": list(self.classes),
            "mask": MASK_FILE,
            "mask_encoding": "png uint8 [256, 256]; bit c = class c; row 0 = lowest y",
            "mask_sha256": self.sha256,
            "annotation": self.annotation,
            "preview": self.preview,
            **self.extra,
        }


def save_scene_bundle(bundle: SceneBundle, directory: str | os.PathLike[str]) -> Path:
    """Write ``scene.json`` and ``mask.png`` into ``directory`` (created); returns the dir."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", pack_mask(bundle.mask), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    (d / MASK_FILE).write_bytes(buf.tobytes())
    (d / SCENE_FILE).write_text(json.dumps(bundle.to_json_dict(), indent=2) + "\n")
    return d


def load_scene_bundle(directory: str | os.PathLike[str]) -> SceneBundle:
    """Read a bundle written by :func:`save_scene_bundle`; verifies the mask's sha256."""
    d = Path(directory)
    meta = json.loads((d / SCENE_FILE).read_text())
    classes = list(meta["classes"])
    raw = np.frombuffer((d / meta.get("mask", MASK_FILE)).read_bytes(), dtype=np.uint8)
    packed = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED)
    if packed is None or packed.ndim != 2:
        raise ValueError(f"{d}: mask is not a single-channel PNG")
    mask = unpack_mask(packed, len(classes))
    want = meta.get("mask_sha256")
    if want is not None and mask_sha256(mask) != want:
        raise ValueError(f"{d}: mask sha256 mismatch (scene.json says {want})")
    known = {"format", "scene_id", "view", "window", "classes", "mask", "mask_encoding",
             "mask_sha256", "annotation", "preview"}
    return SceneBundle(
        scene_id=str(meta["scene_id"]), view=str(meta["view"]),
        window=Window.from_dict(meta["window"]), classes=classes, mask=mask,
        preview=meta.get("preview"), annotation=meta.get("annotation"),
        extra={k: v for k, v in meta.items() if k not in known},
    )


def resolve_store(store_dir: str | os.PathLike[str]) -> Path:
    """The model store directory, absolute: ``store_dir`` if absolute or present in the working
    directory, else under the repository root (the one rule for the library and the service)."""
    p = Path(store_dir)
    if p.is_absolute() or p.exists():
        return p.resolve()
    return (REPO_ROOT / p).resolve()


def list_scene_bundles(store_dir: str | os.PathLike[str] = "model_store") -> list[SceneBundle]:
    """All bundles under ``<store_dir>/scenes/*/scene.json``, sorted by scene id.

    A relative ``store_dir`` is looked up in the cwd first, then in the repository root.
    """
    root = resolve_store(store_dir) / "scenes"
    out = []
    for meta in sorted(root.glob(f"*/{SCENE_FILE}")):
        out.append(load_scene_bundle(meta.parent))
    return sorted(out, key=lambda b: b.scene_id)


def load_view_mask(view: str, store_dir: str | os.PathLike[str] = "model_store"
                   ) -> np.ndarray | None:
    """The ``uint8 [5, 256, 256]`` mask of the bundle whose view is ``view``, or None.

    Use it with the view's window (``view_window(view)``; the bundle stores the same placement).
    """
    root = resolve_store(store_dir) / "scenes"
    cand = root / view / SCENE_FILE
    metas = [cand] if cand.is_file() else sorted(root.glob(f"*/{SCENE_FILE}"))
    for meta in metas:
        if json.loads(meta.read_text()).get("view") == view:
            return load_scene_bundle(meta.parent).mask
    return None


# --- Pictures ---------------------------------------------------------------------------------

def colorize_mask(mask: np.ndarray, classes: list[str] | tuple[str, ...] = CLASSES,
                  base_bgr: np.ndarray | None = None, alpha: float = 0.55) -> np.ndarray:
    """Tint ``base_bgr`` (``uint8 [H, W, 3]``, default black) with the classes of ``mask``.

    Classes are blended in the order walkable, sidewalk, drivable, vegetation, non_drivable, so
    the more specific ones stay visible on top. Returns ``uint8 [H, W, 3]`` BGR, array orientation.
    """
    mask = np.asarray(mask)
    h, w = mask.shape[-2:]
    img = (np.zeros((h, w, 3), np.float32) if base_bgr is None
           else np.asarray(base_bgr, dtype=np.float32).copy())
    painted = np.zeros((h, w), dtype=bool)
    for name in ("walkable", "sidewalk", "drivable", "vegetation", "non_drivable"):
        if name not in classes:
            continue
        sel = mask[list(classes).index(name)] != 0
        rgb = np.array(CLASS_COLORS_RGB[name][::-1], dtype=np.float32)
        if base_bgr is None:  # plain map: first class full colour, later ones blended 50/50
            img[sel & ~painted] = rgb
            img[sel & painted] = 0.5 * img[sel & painted] + 0.5 * rgb
            painted |= sel
        else:
            img[sel] = (1 - alpha) * img[sel] + alpha * rgb
    return np.clip(img, 0, 255).astype(np.uint8)


def render_map_png(bundle: SceneBundle, scale: int = 2) -> bytes:
    """A colour PNG of the bundle's classes, for ``GET /v1/scenes/{id}/map.png``.

    Oriented for humans: rows are flipped so +y world points up and +x right (a map view);
    the picture is ``scale * size`` pixels square. Black = no class / outside the video frame.
    Colours: :data:`CLASS_COLORS_RGB` (overlapping classes are blended).
    """
    img = colorize_mask(bundle.mask, bundle.classes)
    img = np.ascontiguousarray(img[::-1])
    if scale > 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
