"""Headless side-by-side pictures for the evaluation bench (numpy + matplotlib's Agg backend).

No OpenGL is needed: every surface is drawn as a dense area-uniform point sample (300,000
points, each with its face's normal) splatted into a z-buffer with an orthographic camera, and
shaded by |n · light|, so meshes with flipped or inconsistent faces still show. Clouds are
drawn the same way from their points and normals, with larger splats.

`side_by_side(png, panels, view)` writes one PNG: a row per view (the given direction, then
the opposite side), a column per panel (a title and a cloud or a mesh), all panels of a row
with the same camera and the same scale.
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 (the backend must be chosen first)
import numpy as np  # noqa: E402

SIZE = 320        # pixels per panel side
SAMPLES = 300_000  # surface samples per mesh


def sample_mesh(vertices, faces, n=SAMPLES, seed=0):
    """Area-uniform points on a triangle mesh with their (unit) face normals."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    keep = area > 0
    a, b, c, cross, area = a[keep], b[keep], c[keep], cross[keep], area[keep]
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(area), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    points = a[pick] + u[:, None] * (b[pick] - a[pick]) + v[:, None] * (c[pick] - a[pick])
    return points, cross[pick] / area[pick, None]


def camera(view):
    """Orthonormal (right, up, toward-camera) axes for looking at the shape from direction `view`."""
    back = view / np.linalg.norm(view)
    for axis in (np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])):
        if abs(axis @ back) < 0.9:
            break
    right = np.cross(axis, back)
    right /= np.linalg.norm(right)
    return right, np.cross(back, right), back


def render(points, normals, axes, centre, radius, splat):
    """Z-buffered orthographic splatting; returns a SIZE × SIZE grey image (1 = background)."""
    right, up, back = axes
    rel = points - centre
    px = ((rel @ right / radius + 1) * 0.5 * (SIZE - 1)).round().astype(int)
    py = ((1 - rel @ up / radius) * 0.5 * (SIZE - 1)).round().astype(int)
    depth = rel @ back
    light = back + 0.4 * up + 0.3 * right
    shade = 0.15 + 0.8 * np.abs(normals @ (light / np.linalg.norm(light)))
    xs, ys, ds, ss = [], [], [], []
    for dx in range(-(splat // 2), splat - splat // 2):
        for dy in range(-(splat // 2), splat - splat // 2):
            xs.append(px + dx), ys.append(py + dy), ds.append(depth), ss.append(shade)
    x, y, d, s = (np.concatenate(z) for z in (xs, ys, ds, ss))
    inside = (x >= 0) & (x < SIZE) & (y >= 0) & (y < SIZE)
    x, y, d, s = x[inside], y[inside], d[inside], s[inside]
    pixel = y * SIZE + x
    order = np.lexsort((-d, pixel))          # per pixel, the nearest sample first
    pixel, s = pixel[order], s[order]
    first = np.ones(len(pixel), dtype=bool)
    first[1:] = pixel[1:] != pixel[:-1]
    image = np.ones(SIZE * SIZE)
    image[pixel[first]] = s[first]
    return image.reshape(SIZE, SIZE)


def side_by_side(png, panels, view, row_labels=("view", "opposite side")):
    """panels: list of (title, kind, data) with kind "cloud" (data = points, normals), "mesh"
    (data = vertices, faces) or None (data = the text to show instead). Rows: from `view`, then
    from `-view`."""
    drawn = []
    for title, kind, data in panels:
        if kind == "mesh":
            drawn.append((title, *sample_mesh(*data), 2, None))
        elif kind == "cloud":
            drawn.append((title, data[0], data[1], 3, None))
        else:
            drawn.append((title, None, None, 0, data))
    every = np.vstack([d[1] for d in drawn if d[1] is not None])
    lo, hi = every.min(axis=0), every.max(axis=0)
    centre, radius = (lo + hi) / 2, 0.45 * np.linalg.norm(hi - lo)
    views = [np.asarray(view, dtype=float), -np.asarray(view, dtype=float)]
    fig, grid = plt.subplots(len(views), len(drawn), figsize=(2.6 * len(drawn), 2.6 * len(views) + 0.3),
                             squeeze=False)
    for row, v in enumerate(views):
        axes = camera(v)
        for col, (title, pts, nrm, splat, text) in enumerate(drawn):
            ax = grid[row][col]
            ax.set_xticks([]), ax.set_yticks([])
            if pts is None:
                ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes)
            else:
                ax.imshow(render(pts, nrm, axes, centre, radius, splat), cmap="gray", vmin=0, vmax=1)
            if row == 0:
                ax.set_title(title, fontsize=8)
        grid[row][0].set_ylabel(row_labels[row], fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
