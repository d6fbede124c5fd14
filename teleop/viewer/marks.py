"""The classification's marks: a flat ring around a zone and a text label (meshcat objects)."""

from __future__ import annotations

import io

import numpy as np

from teleop.viewer.style import meshcat_geometry


def annulus(r_in: float, r_out: float, segments: int = 64):
    """A flat ring in the local xy plane (meshcat TriangularMeshGeometry), radii in m."""
    g = meshcat_geometry()
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    inner = np.column_stack([r_in * np.cos(a), r_in * np.sin(a), np.zeros(segments)])
    outer = np.column_stack([r_out * np.cos(a), r_out * np.sin(a), np.zeros(segments)])
    verts = np.vstack([inner, outer])
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        faces += [[i, segments + i, segments + j], [i, segments + j, j]]
    return g.TriangularMeshGeometry(verts, np.array(faces))


def label_plate(text: str, color: int, height: float = 0.008):
    """A flat text label (PNG texture on a thin box) in the local xy plane.

    Returns (meshcat Mesh, width m, height m), or None without Pillow.
    """
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:
        return None
    g = meshcat_geometry()
    try:
        font = ImageFont.load_default(size=36)
    except TypeError:  # Pillow < 10.1: bitmap font only
        font = ImageFont.load_default()
    probe = ImageDraw.Draw(Image.new("RGBA", (1, 1)))
    x0, y0, x1, y1 = probe.textbbox((0, 0), text, font=font)
    w, h = x1 - x0 + 16, y1 - y0 + 12
    img = Image.new("RGBA", (w, h), (255, 255, 255, 215))
    draw = ImageDraw.Draw(img)
    rgb = ((color >> 16) & 255, (color >> 8) & 255, color & 255)
    draw.rectangle([0, 0, w - 1, h - 1], outline=rgb + (255,), width=3)
    draw.text((8 - x0, 6 - y0), text, fill=(20, 20, 20, 255), font=font)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    width = height * w / h
    tex = g.ImageTexture(image=g.PngImage(buf.getvalue()))
    mat = g.MeshBasicMaterial(map=tex, transparent=True)
    return g.Mesh(g.Box([width, height, 0.0002]), mat), width, height
