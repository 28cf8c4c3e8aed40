"""Image strips of an augmented image dataset, like the thesis' Figures 5.4-5.6: per row the
observed next frame, the true counterfactual (the simulator's recorded ground truth for the same
action) and the generated one that `ctdg-infer augment` wrote, and their difference.

Only generated transitions whose counterfactual action has a recorded ground truth are shown
(discrete spaces record every other action, so all of them; box spaces almost never).

    python -m ctdg_train strips augmented.mcap --out strips.png [--rows 4]
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from .checkpoint import write_atomically
from .cli import arg
from .dataset import check_output, read_dataset


@dataclass
class Args:
    data: str = arg(help="an image dataset augmented by ctdg-infer, with ground-truth counterfactuals",
                    positional=True)
    out: str = arg(help="PNG to write")
    rows: int = arg(4, "transitions shown, spread evenly over the file", minimum=1)
    scale: int = arg(2, "each pixel drawn as scale x scale", minimum=1)


def triples(ds) -> list[tuple[int, int, int]]:
    """(observed next frame, true counterfactual, generated) frame ids, one per generated
    transition whose action has a recorded ground truth, in file order."""
    g, found = ds.generated, []
    # each observed transition's ground-truth rows, so a generated row searches only its source's
    order = np.argsort(ds.cf_source, kind="stable")
    starts = np.searchsorted(ds.cf_source[order], np.arange(len(ds) + 1))
    for k in range(len(g)):
        src = int(g.source_index[k])
        rows = order[starts[src]:starts[src + 1]]
        match = rows[np.all(np.isclose(ds.cf_action[rows], g.action[k]), axis=1)]
        if len(match):
            found.append((int(ds.next_frame_id[src]), int(ds.cf_next_frame_id[match[0]]), int(g.next_frame_id[k])))
    return found


def main(args: Args) -> None:
    from PIL import Image

    check_output(args.out, args.data)
    ds = read_dataset(args.data, frames=True)
    if ds.metadata["state_kind"] != "image" or not len(ds.generated):
        raise ValueError(f"{args.data}: strips need an image dataset augmented by ctdg-infer")
    found = triples(ds)
    if not found:
        raise ValueError(f"{args.data}: no generated transition has a recorded ground truth to compare with")
    picked = [found[i] for i in np.linspace(0, len(found) - 1, min(args.rows, len(found))).astype(int)]
    rows = []
    for observed, true, generated in picked:
        a, b, c = (ds.frames[i].astype(np.int16) for i in (observed, true, generated))
        # |generated - true|, scaled 4x and inverted so that agreement is white
        difference = (255 - np.clip(4 * np.abs(c - b), 0, 255)).astype(np.uint8)
        gap = np.full((a.shape[0], 4, 3), 255, np.uint8)
        rows.append(np.concatenate([a.astype(np.uint8), gap, b.astype(np.uint8), gap, c.astype(np.uint8), gap,
                                    difference], axis=1))
    grid = np.concatenate([np.concatenate([r, np.full((4, r.shape[1], 3), 255, np.uint8)]) for r in rows])
    image = Image.fromarray(grid)
    image = image.resize((grid.shape[1] * args.scale, grid.shape[0] * args.scale), Image.NEAREST)
    out = io.BytesIO()
    image.save(out, format="png")
    write_atomically(args.out, out.getvalue())
    print(f"wrote {args.out}: {len(picked)} rows of observed next frame, true counterfactual, generated, "
          f"4 x |generated - true| (inverted)")
