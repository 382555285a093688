"""The picture of train.paint_darken: a few training views as they are and with their paint darkened.

    python benchmarks/paint_darken_picture.py WORKSPACE OUT.png     # a workspace superres has run in

Rows: the views of the first instances at four view indices; columns of each block: the view, its paint times 0.4
and times 0.1 (``meshpose.model.augment.DARKEST_PAINT_RATIO``, the darkest the augmentation draws). The masks are
the trainer's (``meshpose.model.backgrounds.foreground_masks``). Reads no ground truth.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from meshpose.model.augment import DARKEST_PAINT_RATIO, darkened_paint, images_to_tensor
from meshpose.model.backgrounds import foreground_masks
from stages.base import Workspace
from stages.catalog.views import view_sets

VIEW_INDICES = (0, 20, 42, 60)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace")
    ap.add_argument("out")
    ap.add_argument("--instances", type=int, default=4, help="view sets shown (the first, by object id)")
    args = ap.parse_args()
    ws = Workspace(Path(args.workspace))
    blocks = []
    for view_set in list(view_sets(ws).values())[:args.instances]:
        views = view_set.images(ws)[list(VIEW_INDICES)]
        x, masks = images_to_tensor(views), torch.from_numpy(foreground_masks(views)).float()
        rows = [darkened_paint(x, masks, torch.full((len(views),), ratio)) for ratio in (1.0, 0.4, DARKEST_PAINT_RATIO)]
        blocks.append(np.concatenate([np.concatenate(list(r.permute(0, 2, 3, 1).mul(255).round().byte().numpy()), 1)
                                      for r in rows], 0))
    picture = np.concatenate(blocks, 1)
    cv2.imwrite(args.out, cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    print(f"{args.out}: {len(blocks)} instances × {len(VIEW_INDICES)} views; rows: paint × 1, × 0.4, × "
          f"{DARKEST_PAINT_RATIO}")


if __name__ == "__main__":
    main()
