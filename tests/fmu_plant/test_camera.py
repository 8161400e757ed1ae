"""The FMU's camera outputs against an independent pinhole model; visibility."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_plant import (
    Plant,
)


from tests.fmu_plant.helpers import *  # noqa: F403 - reference math and constants


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def test_camera_matches_independent_pinhole(fmu: str) -> None:
    rng = np.random.default_rng(1234)
    n_vis = n_behind = n_off = 0
    for i in range(24):
        eul = (rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-math.pi, math.pi))
        pos = rng.uniform(-30, 30, size=3)
        feat = pos + rng.uniform(-40, 40, size=3)
        Rc = random_rotation(rng) if i % 2 else np.array([[P[f"Rc_{a}{b}"] for b in (1, 2, 3)] for a in (1, 2, 3)])
        tc = rng.uniform(-0.5, 0.5, size=3)
        cam = dict(a_u=rng.uniform(500, 1200), a_v=rng.uniform(500, 1200), u0=rng.uniform(300, 400),
                   v0=rng.uniform(200, 300), img_width=768.0, img_height=576.0)  # fmt: skip
        params = {
            "x0": pos[0], "y0": pos[1], "z0": pos[2], "phi0": eul[0], "theta0": eul[1], "psi0": eul[2],
            "feat_x": feat[0], "feat_y": feat[1], "feat_z": feat[2],
            "tc_x": tc[0], "tc_y": tc[1], "tc_z": tc[2], **cam,
            **{f"Rc_{a + 1}{b + 1}": Rc[a, b] for a in range(3) for b in range(3)},
        }  # fmt: skip
        u, v, d, vis = pinhole(pos, rot_zyx(*eul), feat, Rc, tc, cam["a_u"], cam["a_v"], cam["u0"],
                               cam["v0"], cam["img_width"], cam["img_height"])  # fmt: skip
        with Plant(fmu, params=params) as p:
            y = p.outputs()
        assert y["depth"] == pytest.approx(d, rel=1e-12, abs=1e-12)
        assert y["img_u"] == pytest.approx(u, rel=1e-10, abs=1e-9)
        assert y["img_v"] == pytest.approx(v, rel=1e-10, abs=1e-9)
        assert y["visible"] == float(vis)
        n_vis += vis
        n_behind += d <= 0
        n_off += d > 0 and not vis
    assert n_vis and n_behind and n_off  # all three cases exercised


def test_visible_behind_camera_and_off_image(fmu: str) -> None:
    # feature straight above the helicopter: behind the forward-down camera
    with Plant(fmu, params={"feat_x": 13.0, "feat_y": -55.0, "feat_z": -100.0}) as p:
        y = p.outputs()
        assert y["depth"] < 0 and y["visible"] == 0.0
        Rc = np.array([[P[f"Rc_{a}{b}"] for b in (1, 2, 3)] for a in (1, 2, 3)])
        u, v, d, _ = pinhole(np.array([13.0, -55, -55]), np.eye(3), np.array([13.0, -55, -100]), Rc,
                             np.array([0.4, 0, 0.2]), 871, 882, 382, 280, 768, 576)  # fmt: skip
        assert (y["img_u"], y["img_v"], y["depth"]) == pytest.approx((u, v, d), rel=1e-12)
    # yawed away: in front of the camera but outside the image
    with Plant(fmu, params={"psi0": -0.6}) as p:
        y = p.outputs()
        assert y["depth"] > 0 and y["visible"] == 0.0 and y["img_v"] < 0 and 0 <= y["img_u"] < 768
    with Plant(fmu, params={"psi0": -1.2}) as p:
        y = p.outputs()
        assert y["depth"] > 0 and y["visible"] == 0.0 and y["img_u"] >= 768
    # narrowing the image so that the paper's pixel (469.7, 203.4) falls just outside
    for par in ({"img_width": 469.0}, {"img_height": 203.0}):
        with Plant(fmu, params=par) as p:
            assert p.get("visible") == 0.0
    with Plant(fmu, params={"img_width": 470.0, "img_height": 204.0}) as p:
        assert p.get("visible") == 1.0
    # camera exactly at the feature depth plane: depth == 0 -> img = 0, not visible
    with Plant(fmu, params={"feat_x": 13.0 + 0.4 + 1.0, "feat_y": -55.0, "feat_z": -55.0 + 0.2 - 1.0}) as p:
        y = p.outputs()
        assert y["depth"] == pytest.approx(0.0, abs=1e-12)
        if y["depth"] == 0.0:
            assert (y["img_u"], y["img_v"], y["visible"]) == (0.0, 0.0, 0.0)
        else:
            assert y["visible"] == 0.0 or y["depth"] > 0


def test_visible_changes_during_flight_cs_and_me(fmu: str) -> None:
    # yaw spin: the feature leaves and re-enters the image; ME latches visible at state events
    params = {"r0": 1.5, "c1": 0.0, "c2": 0.0}
    with Plant(fmu, params=params) as cs, Plant(fmu, params=params, interface="me") as me:
        seen_cs, seen_me = [], []
        for _ in range(400):
            cs.set_inputs(M * G, 0, 0, 0)
            me.set_inputs(M * G, 0, 0, 0)
            cs.do_step(0.01)
            me.do_step(0.01)
            seen_cs.append(cs.get("visible"))
            seen_me.append(me.get("visible"))
        assert 0.0 in seen_cs and 1.0 in seen_cs
        assert seen_cs == seen_me


# --- state handling, instances -------------------------------------------------------------------
