"""Peer comparison of demonstrator pose estimators (prints a table).

The paper's method (SOR on eq 17 + eq 19-22), the refined method (paper + 6-DOF LM on the
distorted reprojection error) and OpenCV solvePnP (SOLVEPNP_ITERATIVE and SOLVEPNP_SQPNP, on the
undistorted pixels of the same six static markers, zero distortion, the ideal pinhole K), on the
same views: random views (any yaw, camera pitch in [-20, 20] deg and roll in [-10, 10] deg, waist
2-6 m away and projecting into the central part of the image) and the paper's three views, at 0,
0.5, 1 and 2 px Gaussian pixel noise. Markers come from Humanoid.default() at random joint
configurations (only the six static markers enter the pose). Metrics: median position error of
the waist (mm) and median yaw error (deg, rigid.yaw_error_deg); noise-free also the maximum.

    python bench/pose.py [--n-random 1000] [--n-paper 1000] [--seed 0]
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
import torch

from torchmimesis.camera import Camera
from torchmimesis.kinematics import Humanoid
from torchmimesis.pose import estimate_pose
from torchmimesis.rigid import (PAPER_VIEWS, pose_to_matrix, position_error_mm,
                                transform_points, yaw_error_deg)


def random_views(n, cam, gen):
    d = torch.rand(n, generator=gen, dtype=torch.float64) * 4 + 2
    pix = torch.stack([torch.rand(n, generator=gen, dtype=torch.float64) * 400 + 120,
                       torch.rand(n, generator=gen, dtype=torch.float64) * 300 + 90], -1)
    ray = cam.backproject(pix)
    pose = torch.empty(n, 6, dtype=torch.float64)
    pose[:, :3] = ray / ray.norm(dim=-1, keepdim=True) * d[:, None]
    pose[:, 3] = torch.rand(n, generator=gen, dtype=torch.float64) * 360 - 180
    pose[:, 4] = torch.rand(n, generator=gen, dtype=torch.float64) * 40 - 20
    pose[:, 5] = torch.rand(n, generator=gen, dtype=torch.float64) * 20 - 10
    return pose_to_matrix(pose)


def solvepnp(uv, vis, model, cam, flag):
    K = cam.intrinsic_matrix().numpy()
    und = cam.undistort_pixels(uv).numpy()
    out = np.full((uv.shape[0], 4, 4), np.nan)
    obj = model.numpy()
    for i in range(uv.shape[0]):
        m = vis[i].numpy()
        ok, rvec, tvec = cv2.solvePnP(obj[m], und[i][m], K, None, flags=flag)
        if ok:
            R, _ = cv2.Rodrigues(rvec)
            out[i, :3, :3], out[i, :3, 3], out[i, 3, 3] = R, tvec[:, 0], 1
    return torch.from_numpy(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-random", type=int, default=1000)
    ap.add_argument("--n-paper", type=int, default=1000, help="noise draws per paper view")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(args.seed)
    hum, cam = Humanoid.default(), Camera.default()
    lo, hi = hum.joint_limits
    model = hum.static_marker_positions()
    sets = {"random": random_views(args.n_random, cam, gen),
            "paper": pose_to_matrix(torch.tensor(PAPER_VIEWS, dtype=torch.float64))
            .repeat(args.n_paper, 1, 1)}
    methods = ["paper", "refined", "pnp_iterative", "pnp_sqpnp"]
    print(f"{'views':7s} {'noise px':>8s} | " + " | ".join(f"{m:>22s}" for m in methods))
    print(f"{'':7s} {'':>8s} | " + " | ".join(f"{'pos mm':>10s} {'yaw deg':>11s}" for _ in methods))
    rows = []
    for name, T in sets.items():
        n = T.shape[0]
        theta = lo + (hi - lo) * torch.rand(n, lo.shape[0], generator=gen, dtype=torch.float64)
        pts = transform_points(T, hum.marker_positions(theta))            # [n, 16, 3]
        uv0 = cam.project(pts, check=False)                              # limbs may leave the view
        vis = torch.zeros(n, hum.n_markers, dtype=torch.bool)
        vis[:, hum.static_marker_indices] = True                          # pose uses the six static
        for sigma in (0.0, 0.5, 1.0, 2.0):
            uv = uv0 + sigma * torch.randn(uv0.shape, generator=gen, dtype=torch.float64)
            res, cells = {}, []
            t0 = time.time()
            res["paper"] = estimate_pose(uv, vis, hum, cam, method="paper")
            res["refined"] = estimate_pose(uv, vis, hum, cam, method="refined")
            sidx = hum.static_marker_indices
            res["pnp_iterative"] = solvepnp(uv[:, sidx], vis[:, sidx], model, cam, cv2.SOLVEPNP_ITERATIVE)
            res["pnp_sqpnp"] = solvepnp(uv[:, sidx], vis[:, sidx], model, cam, cv2.SOLVEPNP_SQPNP)
            for m in methods:
                pe = position_error_mm(res[m], T)
                ye = yaw_error_deg(res[m], T)
                pe = torch.nan_to_num(pe, nan=float("inf"))
                ye = torch.nan_to_num(ye, nan=180.0)
                cells.append(f"{pe.median().item():10.4g} {ye.median().item():11.4g}")
                frac = ((pe < 1e-3) & (ye < 1e-4)).double().mean().item()
                rows.append((name, sigma, m, pe.median().item(), ye.median().item(),
                             pe.max().item(), ye.max().item(), frac))
            print(f"{name:7s} {sigma:8.1f} | " + " | ".join(cells) + f"   ({time.time() - t0:.1f} s)")
    print("\nper-sequence estimate (reduce='sequence'): 50 sequences of 60 frames at each paper view")
    Tv = pose_to_matrix(torch.tensor(PAPER_VIEWS, dtype=torch.float64))
    TT = Tv[:, None, None].expand(3, 50, 60, 4, 4)
    uvs0 = cam.project(transform_points(TT, model.expand(3, 50, 60, 6, 3)))
    viss = torch.ones(3, 50, 60, 6, dtype=torch.bool)
    for sigma in (1.0, 2.0):
        uvs = uvs0 + sigma * torch.randn(uvs0.shape, generator=gen, dtype=torch.float64)
        for m in ("paper", "refined"):
            Ts = estimate_pose(uvs, viss, hum, cam, method=m, reduce="sequence")
            pe = position_error_mm(Ts, Tv[:, None])
            ye = yaw_error_deg(Ts, Tv[:, None])
            print(f"  {sigma:.1f} px {m:8s} median position {pe.median().item():7.3f} mm, "
                  f"median yaw {ye.median().item():6.3f} deg")
    print("\nnoise-free: worst view (position mm, yaw deg) and fraction of views recovered to "
          "< 1e-6 m and < 1e-4 deg")
    for name, sigma, m, _, _, pmax, ymax, frac in rows:
        if sigma == 0:
            print(f"  {name:7s} {m:14s} {pmax:10.3g} mm {ymax:10.3g} deg   {100 * frac:6.2f} %")
    return rows


if __name__ == "__main__":
    main()
