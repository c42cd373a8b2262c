"""Scene semantics tool: render scene bundles and previews from the annotations, and check them.

Usage (from the repository root; any of the three forms)::

    .venv/bin/python tools/scene_tool.py render              # all four views
    .venv/bin/python -m tools.scene_tool render --views eth hotel
    .venv/bin/python tools/scene_tool.py check --write-docs  # table -> docs/scenes.md
    .venv/bin/python tools/scene_tool.py misses students --density   # explain the misses
    .venv/bin/python tools/scene_tool.py overlay zara --out /tmp/zara.png   # annotating aid

``render`` reads ``annotations/<view>.json``, rasterises it into the view's window
(:func:`ssp.data.ethucy.view_window`), writes the bundle ``model_store/scenes/<view>/`` (scene.json
+
mask.png) and the preview ``docs/scenes/<view>.png``: the reference frame warped to the top-down
window, classes tinted, every recording of the view drawn (subsampled), +y up.

``check`` computes, per recording, the share of ground-truth points on walkable or sidewalk
pixels of the committed bundle of its view, and (with ``--write-docs``) replaces the table between
the ``<!-- check:begin -->`` / ``<!-- check:end -->`` markers of ``docs/scenes.md``.

``misses`` lists, per recording of a view, the missed points by kind with their number of agents,
the image cells where they gather, optionally the point density inside every polygon
(``--density``) and a picture of them (``--out``).

``overlay`` draws the annotation polygons over the reference image with a labelled pixel grid, the
recordings' trajectories (through ``world_to_image``) and, for eth/hotel, the ETH obstacle map.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from ssp.commands.options import add_data_argument  # noqa: E402
from ssp.core.geometry import Window  # noqa: E402
from ssp.data.ethucy import REPO_ROOT, VIEWS, data_dir, load_recording, load_scenes, view_window  # noqa: E402
from ssp.data.semantics import (  # noqa: E402
    CLASS_COLORS_RGB,
    CLASSES,
    SceneBundle,
    annotation_image_masks,
    colorize_mask,
    labels_at,
    load_annotation,
    load_scene_bundle,
    project_world_to_image,
    rasterize_annotation,
    save_scene_bundle,
)

log = logging.getLogger("scene_tool")

PREVIEW_SCALE = 2
CHECK_BEGIN = "<!-- check:begin -->"
CHECK_END = "<!-- check:end -->"
TRACK_COLORS_BGR = [(0, 0, 255), (255, 0, 255), (0, 140, 255)]


def annotation_path(view: str) -> Path:
    return REPO_ROOT / "annotations" / f"{view}.json"


def bundle_dir(view: str, store: Path) -> Path:
    return store / "scenes" / view


def view_recordings(view: str, root: Path) -> list[str]:
    """Recording names filmed from ``view`` (e.g. crowds_zara01..03 for zara)."""
    return sorted(r for r, v in load_scenes(root)["recording_view"].items() if v == view)


def recording_points(rec: str, root: Path) -> np.ndarray:
    """``[N, 2]`` world metres of every row of ``trajectories/<rec>.txt``."""
    return np.asarray(load_recording(root / "trajectories" / f"{rec}.txt")[:, 2:4])


def _display_transform(window: Window, scale: int) -> np.ndarray:
    """3x3: world metres -> display pixel *index* coords of a ``scale``-times upsampled window."""
    k = scale / window.spec.resolution
    return np.array([[k, 0.0, -k * window.x0 - 0.5],
                     [0.0, k, -k * window.y0 - 0.5],
                     [0.0, 0.0, 1.0]])


def render_preview(view: str, mask: np.ndarray, window: Window, root: Path,
                   scale: int = PREVIEW_SCALE, max_points: int = 1500) -> np.ndarray:
    """The preview picture of one view: BGR uint8 ``[scale*256, scale*256 + 190, 3]``.

    Left: the reference frame warped to the top-down window (+y up), classes tinted and outlined,
    the view's recordings drawn (at most ``max_points`` random points each); right: a legend.
    """
    v = load_scenes(root)["views"][view]
    img = cv2.imread(str(root / v["reference_image"]), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(root / v["reference_image"])
    n = window.spec.size * scale
    m = _display_transform(window, scale) @ np.asarray(v["image_to_world"], dtype=np.float64)
    warped = cv2.warpPerspective(img, m, (n, n), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    # Display pixels whose world point is behind the camera would wrap around: blank them.
    jj, ii = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5, indexing="ij")
    world = window.pixel_to_world(np.stack([ii, jj], -1) / scale)
    uv = project_world_to_image(world, np.asarray(v["world_to_image"]))
    w, h = v["image_size_wh"]
    with np.errstate(invalid="ignore"):
        inside = (np.isfinite(uv).all(-1) & (uv[..., 0] > -0.5) & (uv[..., 0] < w - 0.5)
                  & (uv[..., 1] > -0.5) & (uv[..., 1] < h - 0.5))
    warped[~inside] = (40, 40, 40)
    big_mask = np.repeat(np.repeat(mask, scale, axis=1), scale, axis=2)
    out = colorize_mask(big_mask, CLASSES, base_bgr=warped, alpha=0.35)
    for name in ("walkable", "sidewalk", "drivable", "vegetation", "non_drivable"):
        contours, _ = cv2.findContours(big_mask[CLASSES.index(name)], cv2.RETR_LIST,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, CLASS_COLORS_RGB[name][::-1], 1)
    to_disp = _display_transform(window, scale)
    rng = np.random.default_rng(0)
    for i, rec in enumerate(view_recordings(view, root)):
        pts = recording_points(rec, root)
        if len(pts) > max_points:
            pts = pts[np.sort(rng.choice(len(pts), max_points, replace=False))]
        d = pts @ to_disp[:2, :2].T + to_disp[:2, 2]
        for x, y in np.round(d).astype(int):
            if 0 <= x < n and 0 <= y < n:
                cv2.circle(out, (int(x), int(y)), 1, TRACK_COLORS_BGR[i % 3], -1)
    out = np.ascontiguousarray(out[::-1])  # +y up for humans
    panel = np.full((n, 190, 3), 30, dtype=np.uint8)
    _legend(panel, view, window, view_recordings(view, root))
    return np.hstack([out, panel])


def _legend(img: np.ndarray, view: str, window: Window, recs: list[str]) -> None:
    """Write the view name, window placement, class colours and recordings into ``img``."""
    font, white = cv2.FONT_HERSHEY_SIMPLEX, (255, 255, 255)
    lines = [f"view {view}", f"x0 {window.x0:.1f} m, y0 {window.y0:.1f} m",
             f"{window.spec.extent_m:.1f} m square", "+x right, +y up"]
    y = 6
    for text in lines:
        y += 16
        cv2.putText(img, text, (8, y), font, 0.42, white, 1, cv2.LINE_AA)
    y += 8
    for name in CLASSES:
        y += 16
        cv2.rectangle(img, (8, y - 10), (20, y), CLASS_COLORS_RGB[name][::-1], -1)
        cv2.putText(img, name, (26, y), font, 0.42, white, 1, cv2.LINE_AA)
    y += 8
    for i, rec in enumerate(recs):
        y += 16
        cv2.circle(img, (14, y - 5), 3, TRACK_COLORS_BGR[i % 3], -1)
        cv2.putText(img, rec, (26, y), font, 0.42, white, 1, cv2.LINE_AA)
    y += 24
    cv2.putText(img, "grey: outside the frame", (8, y), font, 0.4, white, 1, cv2.LINE_AA)


def cmd_render(args: argparse.Namespace) -> int:
    """Rasterise each view's annotation into its bundle and write its preview."""
    root = data_dir(args.data)
    store = Path(args.store)
    docs = Path(args.docs)
    for view in args.views:
        ann_file = annotation_path(view)
        ann = load_annotation(ann_file)
        window = view_window(view, root)
        mask = rasterize_annotation(ann, view, window, data_root=root)
        preview = docs / "scenes" / f"{view}.png"
        bundle = SceneBundle(scene_id=view, view=view, window=window, classes=list(CLASSES),
                             mask=mask, preview=_rel(preview), annotation=_rel(ann_file))
        out = save_scene_bundle(bundle, bundle_dir(view, store))
        preview.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(preview), render_preview(view, mask, window, root),
                    [cv2.IMWRITE_PNG_COMPRESSION, 9])
        shares = ", ".join(f"{k} {v:.1%}" for k, v in bundle.class_shares().items())
        log.info("%s: bundle %s, preview %s (%s)", view, out, preview, shares)
    return 0


def _rel(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(p)


#: Per-point outcome of the check, in the order the columns are filled (first that applies).
CATEGORIES = ("walkable", "off_frame", "drivable", "obstacle", "vegetation", "unlabelled")


def point_categories(bundle: SceneBundle, view_info: dict, pts: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Classify world points ``[N, 2]`` against a bundle.

    Returns ``(category [N] int index into CATEGORIES, uv [N, 2] reference-image pixels)``:
    walkable = on walkable or sidewalk; the misses are, first that applies, off frame (outside
    the video frame), on drivable, on obstacle (non_drivable), on vegetation only, unlabelled.
    """
    w, h = view_info["image_size_wh"]
    c = {name: bundle.classes.index(name) for name in CLASSES}
    labels = labels_at(bundle.mask, bundle.window, pts)
    uv = project_world_to_image(pts, np.asarray(view_info["world_to_image"]))
    with np.errstate(invalid="ignore"):
        r = np.floor(uv + 0.5)
        inframe = (np.isfinite(uv).all(-1) & (r[:, 0] >= 0) & (r[:, 0] < w)
                   & (r[:, 1] >= 0) & (r[:, 1] < h))
    cat = np.full(len(pts), CATEGORIES.index("unlabelled"), dtype=np.int64)
    for name, sel in [("vegetation", labels[:, c["vegetation"]]),
                      ("obstacle", labels[:, c["non_drivable"]]),
                      ("drivable", labels[:, c["drivable"]]),
                      ("off_frame", ~inframe),
                      ("walkable", labels[:, c["walkable"]] | labels[:, c["sidewalk"]])]:
        cat[sel] = CATEGORIES.index(name)  # later assignments take precedence
    return cat, uv


def check_rows(store: Path, root: Path, views: list[str]) -> list[dict[str, object]]:
    """Per recording: point count and the share of points in each of :data:`CATEGORIES`."""
    scenes = load_scenes(root)
    rows: list[dict[str, object]] = []
    for view in views:
        bundle = load_scene_bundle(bundle_dir(view, store))
        for rec in view_recordings(view, root):
            cat, _ = point_categories(bundle, scenes["views"][view], recording_points(rec, root))
            row: dict[str, object] = {"recording": rec, "view": view, "points": int(len(cat))}
            row.update({k: float((cat == i).mean()) for i, k in enumerate(CATEGORIES)})
            rows.append(row)
    return rows


_SHARE_KEYS = CATEGORIES


def _total_row(label: str, rows: list[dict[str, object]]) -> dict[str, object]:
    tot = sum(int(r["points"]) for r in rows)  # type: ignore[call-overload]
    out: dict[str, object] = {"recording": label, "view": "", "points": tot}
    for k in _SHARE_KEYS:
        out[k] = (sum(float(r[k]) * int(r["points"]) for r in rows)  # type: ignore
                  / max(tot, 1))
    return out


def format_table(rows: list[dict[str, object]]) -> str:
    """Markdown table: one line per recording, then one per view and the total."""
    head = ("| recording | view | points | on walkable or sidewalk | misses: off frame "
            "| on drivable | on obstacle | on vegetation only | unlabelled |")
    lines = [head, "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    views = list(dict.fromkeys(str(r["view"]) for r in rows))
    totals = [_total_row(f"*view {v}*", [r for r in rows if r["view"] == v]) for v in views]
    for r in rows + totals + [_total_row("**all**", rows)]:
        lines.append(f"| {r['recording']} | {r['view']} | {r['points']} | "
                     + " | ".join(f"{float(r[k]):.1%}" for k in _SHARE_KEYS) + " |")  # type: ignore
    return "\n".join(lines)


def format_shares(store: Path, views: list[str]) -> str:
    """Markdown table: share of the window's pixels carrying each class, per view."""
    lines = ["| view | " + " | ".join(CLASSES) + " | any class |",
             "|---|" + "---:|" * (len(CLASSES) + 1)]
    for view in views:
        b = load_scene_bundle(bundle_dir(view, store))
        shares = " | ".join(f"{v:.1%}" for v in b.class_shares().values())
        lines.append(f"| {view} | {shares} | {b.mask.any(0).mean():.1%} |")
    return "\n".join(lines)


def cmd_check(args: argparse.Namespace) -> int:
    """Print the walkable-share table (and the class shares); optionally put it in the docs."""
    root = data_dir(args.data)
    table = format_table(check_rows(Path(args.store), root, args.views))
    table += "\n\nClass shares of the 256 x 256 window (0.1 m pixels):\n\n"
    table += format_shares(Path(args.store), args.views)
    print(table)
    if args.write_docs:
        doc = Path(args.docs) / "scenes.md"
        text = doc.read_text() if doc.exists() else f"{CHECK_BEGIN}\n{CHECK_END}\n"
        if CHECK_BEGIN not in text or CHECK_END not in text:
            text += f"\n{CHECK_BEGIN}\n{CHECK_END}\n"
        pre, rest = text.split(CHECK_BEGIN, 1)
        _, post = rest.split(CHECK_END, 1)
        cmd = "python tools/scene_tool.py check --write-docs"
        doc.write_text(f"{pre}{CHECK_BEGIN}\n<!-- generated by `{cmd}` -->\n\n{table}\n\n"
                       f"{CHECK_END}{post}")
        log.info("table written to %s", doc)
    return 0


def cmd_misses(args: argparse.Namespace) -> int:
    """Where the check's misses are, and point densities inside each annotated polygon."""
    root = data_dir(args.data)
    view = args.view
    v = load_scenes(root)["views"][view]
    bundle = load_scene_bundle(bundle_dir(view, Path(args.store)))
    ann = load_annotation(REPO_ROOT / bundle.annotation) if bundle.annotation else None
    all_uv = []
    for rec in view_recordings(view, root):
        rows = load_recording(root / "trajectories" / f"{rec}.txt")
        cat, uv = point_categories(bundle, v, rows[:, 2:4])
        parts = []
        for i, name in enumerate(CATEGORIES[1:], start=1):
            sel = cat == i
            if sel.any():
                parts.append(f"{name} {int(sel.sum())} pts / {len(np.unique(rows[sel, 1]))} agents")
        print(f"{rec}: {len(cat)} points, misses: {', '.join(parts) or 'none'}")
        miss = cat != 0
        cells: dict[tuple[int, int], list[int]] = {}
        for (u, vv), c in zip(np.floor(uv[miss] / args.cell).astype(int), cat[miss], strict=True):
            cells.setdefault((int(u) * args.cell, int(vv) * args.cell), []).append(int(c))
        for (u, vv), cs in sorted(cells.items(), key=lambda kv: -len(kv[1])):
            if len(cs) >= args.min_points:
                top = CATEGORIES[int(np.bincount(cs).argmax())]
                print(f"    image cell u {u}..{u + args.cell} v {vv}..{vv + args.cell}: "
                      f"{len(cs)} misses, mostly {top}")
        all_uv.append(uv[miss])
        if ann is not None and args.density:
            w, h = v["image_size_wh"]
            for k, poly in enumerate(ann["polygons"]):
                layer = np.zeros((h + 100, w + 100), np.uint8)  # 50 px margin on each side
                pts = np.round((np.asarray(poly["points"]) + 50) * 16).astype(np.int32)
                cv2.fillPoly(layer, [pts.reshape(-1, 1, 2)], 1, shift=4)
                r = np.floor(uv + 0.5).astype(np.int64) + 50
                ok = ((r >= 0) & (r < [w + 100, h + 100])).all(-1)
                n_in = int(layer[r[ok, 1], r[ok, 0]].sum())
                area = max(int(layer.sum()), 1)
                print(f"    polygon {k:2d} {poly['class']:<12s} {1000 * n_in / area:8.2f} "
                      f"points per 1000 px  ({poly['note'][:60]})")
    if args.out:
        img = cv2.imread(str(root / v["reference_image"]), cv2.IMREAD_COLOR)
        for u, vv in np.concatenate(all_uv):
            cv2.circle(img, (int(round(u)), int(round(vv))), 2, (0, 0, 255), -1)
        cv2.imwrite(args.out, img)
        log.info("wrote %s", args.out)
    return 0


def cmd_overlay(args: argparse.Namespace) -> int:
    """Annotating aid: polygons, pixel grid, trajectories (and obstacle map) over the frame."""
    root = data_dir(args.data)
    view = args.view
    v = load_scenes(root)["views"][view]
    img = cv2.imread(str(root / v["reference_image"]), cv2.IMREAD_COLOR)
    h, w = img.shape[:2]
    if args.obstacles and "obstacle_map" in v:
        obs = cv2.imread(str(root / v["obstacle_map"]), cv2.IMREAD_GRAYSCALE) > 0
        img[obs] = (0.4 * img[obs] + 0.6 * np.array([255, 255, 0])).astype(np.uint8)
    ann_file = Path(args.annotation) if args.annotation else annotation_path(view)
    ann = load_annotation(ann_file) if ann_file.exists() else None
    if ann is not None and not args.no_fill:
        img = colorize_mask(annotation_image_masks(ann), CLASSES, base_bgr=img, alpha=0.3)
    hmat = np.asarray(v["world_to_image"])
    for i, rec in enumerate(view_recordings(view, root)):
        uv = project_world_to_image(recording_points(rec, root)[:: args.every], hmat)
        uv = np.floor(uv[np.isfinite(uv).all(-1)] + 0.5).astype(np.int64)  # nearest pixel
        uv = uv[((uv >= 0) & (uv < [w, h])).all(-1)]
        img[uv[:, 1], uv[:, 0]] = TRACK_COLORS_BGR[i % 3]
    s = args.scale
    big = cv2.resize(img, (w * s, h * s), interpolation=cv2.INTER_NEAREST)
    if ann is not None:
        for poly in ann["polygons"]:
            pts = (np.asarray(poly["points"], dtype=np.float64) * s + (s - 1) / 2).astype(np.int32)
            col = CLASS_COLORS_RGB[poly["class"]][::-1]
            cv2.polylines(big, [pts.reshape(-1, 1, 2)], True, col, 1, cv2.LINE_AA)
    x0, x1, y0, y1 = args.crop if args.crop else (0, w, 0, h)
    for x in range(0, w, args.grid):
        cv2.line(big, (x * s, 0), (x * s, h * s), (0, 255, 0), 1)
        for yy in range(max(y0, 0), y1, max(100, args.grid * 2)):
            cv2.putText(big, str(x), (x * s + 2, yy * s + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (255, 255, 255), 1)
    for y in range(0, h, args.grid):
        cv2.line(big, (0, y * s), (w * s, y * s), (0, 255, 0), 1)
        for xx in range(max(x0, 0), x1, max(100, args.grid * 2)):
            cv2.putText(big, str(y), (xx * s + 2, y * s + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (255, 255, 255), 1)
    big = big[y0 * s:y1 * s, x0 * s:x1 * s]
    cv2.imwrite(args.out, big)
    log.info("wrote %s", args.out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scene_tool", description=__doc__.split("\n")[0])
    add_data_argument(p)
    p.add_argument("--store", default=str(REPO_ROOT / "model_store"), help="model store dir")
    p.add_argument("--docs", default=str(REPO_ROOT / "docs"), help="docs dir")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="annotations -> bundles + previews")
    r.add_argument("--views", nargs="+", default=list(VIEWS), choices=VIEWS)
    r.set_defaults(func=cmd_render)
    c = sub.add_parser("check", help="share of trajectory points on walkable/sidewalk")
    c.add_argument("--views", nargs="+", default=list(VIEWS), choices=VIEWS)
    c.add_argument("--write-docs", action="store_true", help="update docs/scenes.md")
    c.set_defaults(func=cmd_check)
    m = sub.add_parser("misses", help="where the check's misses are (image cells, agents)")
    m.add_argument("view", choices=VIEWS)
    m.add_argument("--cell", type=int, default=50, help="image cell size in px")
    m.add_argument("--min-points", type=int, default=5, help="list cells with this many misses")
    m.add_argument("--density", action="store_true",
                   help="also print the point density inside every annotation polygon")
    m.add_argument("--out", default=None, help="write the misses over the reference image")
    m.set_defaults(func=cmd_misses)
    o = sub.add_parser("overlay", help="annotation + grid + trajectories over the reference image")
    o.add_argument("view", choices=VIEWS)
    o.add_argument("--out", required=True)
    o.add_argument("--annotation", default=None, help="annotation JSON (default: committed one)")
    o.add_argument("--scale", type=int, default=2)
    o.add_argument("--grid", type=int, default=50)
    o.add_argument("--every", type=int, default=3, help="draw every n-th trajectory point")
    o.add_argument("--crop", type=int, nargs=4, metavar=("X0", "X1", "Y0", "Y1"), default=None)
    o.add_argument("--obstacles", action="store_true", help="tint the ETH obstacle map (cyan)")
    o.add_argument("--no-fill", action="store_true", help="outlines only")
    o.set_defaults(func=cmd_overlay)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run a subcommand; a missing data directory, annotation or bundle is one
    ``scene_tool: error: ...`` line and exit code 2 (as ``ssp``), not a traceback."""
    from ssp.cli import EXIT_USAGE, UserError, error_line

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (OSError, UserError) as e:
        print(error_line(e).replace("ssp:", "scene_tool:", 1), file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
