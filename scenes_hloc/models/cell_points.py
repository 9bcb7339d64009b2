"""The fine level of a coarse grid whose cells carry their own points (``aliked_cells``): a coarse match between
two cells is the match of their points, which ALIKED's score map placed at sub-pixel precision in each cell.

Nothing here is learnt: the points come with the backbone's features, so SCENES' fine loss measures them but
trains no weight, as with XFeat-LoFTR's frozen refinement.
"""
import torch
import torch.nn as nn

from .aliked_cells import STRIDE

WINDOW = STRIDE  # a point lies in its 8 x 8 cell: the reach of the "refinement" from the cell's corner


class CellPoints(nn.Module):
    def forward(self, points0, points1, data):
        """points0 [N, L, 2], points1 [N, S, 2]: each cell's point in input pixels.

        Reads b_ids, i_ids, j_ids (M matches, training pads included), hw1_c, mconf (the M' predicted matches,
        ahead of the pads) and scale0, scale1 where given; writes expec_f [M, 3] = (x, y, 1) with x, y image1's
        point from its cell's corner less half the window, in units of half the window (in [-1.5, 1.25]: a refined
        point may sit up to 2 px outside its cell; a unit spread: there is no uncertainty to weigh by), mkpts0_f,
        mkpts1_f [M', 2] (pads dropped) and the window W.
        """
        b_ids, i_ids, j_ids = data["b_ids"], data["i_ids"], data["j_ids"]
        data["W"] = WINDOW
        half = WINDOW // 2
        point1 = points1[b_ids, j_ids]
        corner1 = torch.stack([j_ids % data["hw1_c"][1], j_ids // data["hw1_c"][1]], 1) * STRIDE
        offset = (point1 - corner1 - half) / half
        data["expec_f"] = torch.cat([offset, offset.new_ones(len(offset), 1)], 1)
        scale0 = data["scale0"][b_ids] if "scale0" in data else 1.0
        scale1 = data["scale1"][b_ids] if "scale1" in data else 1.0
        matched = len(data["mconf"])
        data["mkpts0_f"] = (points0[b_ids, i_ids] * scale0)[:matched]
        data["mkpts1_f"] = (point1 * scale1)[:matched]
