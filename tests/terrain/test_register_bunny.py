"""The fallback path (ISS + FPFH + RANSAC, then point-to-plane ICP) on PCL's own registration
test data: the Stanford bunny scans bun0 -> bun4, from the 90 deg-rotated, shifted start of PCL's
SAC-IA test (test/registration/test_sac_ia.cpp), against PCL's ground-truth transform
(``bun0_to_bun4_groundtruth``, test_registration.cpp). See the data's PROVENANCE.txt.

ICP started at the ground truth itself settles 0.7-1.0 deg from it (the scans are sparse, ~5 mm
spacing; PCL's own ICP tests accept answers several degrees off), so 1 deg / 2 mm is the data's
limit, not a loose tolerance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dicvd.terrain.register import FpfhParams, IcpParams, register_fpfh
from tests.helpers import SHARED_DATA

DATA = SHARED_DATA / "pcl-registration"

#: PCL's bun0 -> bun4 ground truth (metres)
GT = np.array([[0.825336, 0, -0.564642, 0.037267], [0, 1, 0, 0], [0.564642, 0, 0.825336, 0.038325], [0, 0, 0, 1]])

#: the bunny's scale: ~5 mm between points (the terrain defaults assume ~0.75 mm)
BUNNY_FPFH = FpfhParams(voxel_mm=0.0, normal_radius_mm=15.0, salient_radius_mm=10.0, non_max_radius_mm=10.0,
                        feature_radius_mm=30.0, ransac_distance_mm=10.0, attempts=3)
BUNNY_ICP = IcpParams(normal_radius_mm=15.0, max_distance_mm=20.0, levels=3, max_sigma_mm=0.0)


def read_pcd_xyz(path: Path) -> np.ndarray:
    """x, y, z of an ASCII PCD file (m)."""
    lines = path.read_text().splitlines()
    start = next(i for i, s in enumerate(lines) if s.startswith("DATA")) + 1
    return np.array([[float(v) for v in s.split()[:3]] for s in lines[start:] if s.strip()])


def rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def errors(T_est_mm: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error mm) of a bun0 -> bun4 transform in mm."""
    G = GT.copy()
    G[:3, 3] *= 1000.0
    dR = T_est_mm[:3, :3] @ G[:3, :3].T
    ang = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    return ang, float(np.linalg.norm(T_est_mm[:3, 3] - G[:3, 3]))


@pytest.fixture(scope="module")
def bunny():
    if not (DATA / "bun0.pcd").exists():
        pytest.fail(f"PCL bunny scans missing: {DATA}")
    return read_pcd_xyz(DATA / "bun0.pcd") * 1000.0, read_pcd_xyz(DATA / "bun4.pcd") * 1000.0


def test_bunny_fpfh_icp_within_1deg_2mm(bunny):
    bun0, bun4 = bunny
    T0 = rz(90.0)
    T0[:3, 3] = [100_000.0, 0.0, 0.0]            # PCL's SAC-IA start: 90 deg about z, 100 m along x
    src = bun0 @ T0[:3, :3].T + T0[:3, 3]
    assert errors(T0)[0] > 60                    # the start is far from the answer
    res = register_fpfh(src, bun4, BUNNY_FPFH, BUNNY_ICP)
    assert not res.reason
    T = res.T @ T0                               # bun0 -> bun4
    ang, dt = errors(T)
    print(f"bunny bun0->bun4: rotation error {ang:.3f} deg, translation error {dt:.3f} mm, "
          f"fitness {res.fitness:.3f}, rmse {res.rmse_mm:.2f} mm")
    assert ang <= 1.0 and dt <= 2.0
    # PCL's SAC-IA acceptance (mean squared NN distance < 0.0005 m^2) is far looser; this is the check it makes
    from scipy.spatial import cKDTree
    moved = bun0 @ T[:3, :3].T + T[:3, 3]
    d = cKDTree(bun4).query(moved)[0] / 1000.0
    assert float(np.mean(d ** 2)) < 0.0005


def test_bunny_without_rotation_is_the_same_answer(bunny):
    """The result does not depend on the start: the same pair from PCL's plain (unrotated) start."""
    bun0, bun4 = bunny
    res = register_fpfh(bun0, bun4, BUNNY_FPFH, BUNNY_ICP)
    ang, dt = errors(res.T)
    assert ang <= 1.0 and dt <= 2.0
