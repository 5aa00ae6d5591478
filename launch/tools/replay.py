"""Recorded trials and `falconet replay`: a trial's text frames turned into an animated GIF or a PNG strip. A
recording is JSON: {"domain", "seed", "trial", "outcome", "frames": [text, ...]}, one frame per step as the
world's `text()` gives it: grid rows (no spaces), then any status lines; the last line is the step counter.
The renderer only needs a palette per domain, so every world that has `text()` can be replayed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from PIL import Image, ImageDraw, ImageFont

CELL = 22  # pixels per grid cell

# char -> (fill colour, label drawn on top or None, shape)
Style = tuple[tuple[int, int, int], str | None, str]
GRASS, ROAD, EMPTY = (186, 220, 160), (150, 150, 150), (236, 236, 228)
PALETTES: dict[str, dict[str, Style]] = {
    "herding": {
        ".": (GRASS, None, "cell"),
        "=": ((150, 105, 60), None, "cell"),
        "o": ((255, 255, 255), None, "circle"),
        **{str(i): ((40, 70, 170), str(i), "triangle") for i in range(10)},
    },
    "traffic": {
        ".": (EMPTY, None, "cell"),
        "#": (ROAD, None, "cell"),
        **{str(i): ((230, 180, 60), str(i), "cell") for i in range(1, 10)},
        **{c: ((200, 40, 40), c, "circle") for c in "ABCDEF*"},
    },
    "minefield": {
        ".": (EMPTY, None, "cell"),
        "*": ((60, 60, 60), None, "circle"),
        "T": ((40, 160, 60), "T", "cell"),
        **{c: ((200, 40, 40), c, "triangle") for c in "^/>\\v<"},
    },
}


def recording(domain: str, seed: int, trial: int, frames: list[str], outcome: str) -> dict[str, Any]:
    return {"domain": domain, "seed": seed, "trial": trial, "outcome": outcome, "frames": frames}


def split_frame(frame: str) -> tuple[list[str], str]:
    """(grid rows, step-counter line) of one text frame."""
    lines = frame.split("\n")
    grid = []
    for line in lines:
        if " " in line or not line:
            break
        grid.append(line)
    if not grid:
        raise ValueError("frame has no grid rows")
    return grid, lines[-1]


def draw_frame(domain: str, frame: str, title: str) -> Image.Image:
    """One frame as an image: the grid in the domain's palette, a title line and the step counter."""
    palette = PALETTES.get(domain, {})
    grid, status = split_frame(frame)
    width, height = max(len(r) for r in grid) * CELL, len(grid) * CELL
    image = Image.new("RGB", (width, height + 2 * CELL), (255, 255, 255))
    pen = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    background = palette.get(".", (EMPTY, None, "cell"))[0]
    for y, row in enumerate(grid):
        for x, char in enumerate(row):
            fill, label, shape = palette.get(char, ((255, 0, 255), char, "cell"))
            box = (x * CELL, CELL + y * CELL, (x + 1) * CELL - 1, CELL + (y + 1) * CELL - 1)
            if shape == "cell":
                pen.rectangle(box, fill=fill)
            else:
                pen.rectangle(box, fill=background)
                if shape == "circle":
                    pen.ellipse((box[0] + 3, box[1] + 3, box[2] - 3, box[3] - 3), fill=fill, outline=(0, 0, 0))
                else:
                    pen.polygon(
                        [((box[0] + box[2]) / 2, box[1] + 2), (box[0] + 2, box[3] - 2), (box[2] - 2, box[3] - 2)],
                        fill=fill,
                        outline=(0, 0, 0),
                    )
            if label:
                pen.text(
                    (box[0] + 7, box[1] + 5), label, fill=(255, 255, 255) if shape != "cell" else (0, 0, 0), font=font
                )
    pen.text((4, 5), title, fill=(0, 0, 0), font=font)
    pen.text((4, height + CELL + 5), status, fill=(0, 0, 0), font=font)
    return image


def render(record: dict[str, Any], out: Path, every: int = 1, strip_columns: int = 8) -> Path:
    """Write a GIF (out ends in .gif) or a PNG strip of every `every`-th frame (anything else)."""
    if not record.get("frames"):
        raise ValueError("recording has no frames")
    title = f"{record['domain']} seed {record['seed']} trial {record['trial']}: {record['outcome']}"
    frames = record["frames"][::every]
    if record["frames"][-1] is not frames[-1]:
        frames.append(record["frames"][-1])
    images = [draw_frame(record["domain"], f, title) for f in frames]
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        images[0].save(out, save_all=True, append_images=images[1:], duration=250, loop=0)
        return out
    cols = min(strip_columns, len(images))
    rows = -(-len(images) // cols)
    w, h = images[0].size
    sheet = Image.new("RGB", (cols * w, rows * h), (255, 255, 255))
    for i, img in enumerate(images):
        sheet.paste(img, ((i % cols) * w, (i // cols) * h))
    sheet.save(out)
    return out


def load(path: Path) -> dict[str, Any]:
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read recording {path}: {exc}") from exc
    for key in ("domain", "seed", "trial", "outcome", "frames"):
        if key not in record:
            raise ValueError(f"recording {path} has no {key!r}")
    return record
