"""Record the single-point reference of test_features.test_single_point_bit_identical_to_reference.

Run with the *reference* tree on PYTHONPATH (the FMU is built into HELIVS_CACHE_DIR, never into
the tree), e.g. for main before the multi-point change::

    PYTHONDONTWRITEBYTECODE=1 PYTHONPATH=/path/to/main HELIVS_CACHE_DIR=/tmp/ref-cache \
        python tests/fmu_plant/data/record_single_point_reference.py out.json

The run: FMI 2.0 Co-Simulation, the paper scenario's plant (scenarios/paper.toml: x0, y0, z0 =
the FMU's start values), 60 s at the 2 ms control period with controller-like inputs that change
every step (``inputs(k)`` below). Stored: the SHA-256 of every
step's output_vector (the Real outputs of OUTPUT_NAMES then visible, float64 little-endian) and
the exact values (float.hex) once per second.
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import sys

import numpy as np

H, N, EVERY = 0.002, 30000, 500
M, G = 4.5, 9.81


C1 = 1.5 * 0.00445 * math.sqrt(M * G)
C2 = 0.00445 * (M * G) ** 1.5 + 0.63 - C1 * M * G
L1, L2, L3 = 0.232, 0.735, 0.0567


def inputs(k: int) -> tuple[float, float, float, float]:
    """Near hover: thrust ~ m g and the reaction torque cancelled (P tau = (c1 u + c2) e3), plus
    small torques that change every step, so the helicopter sways and turns and the feature
    leaves and re-enters the image (pixel, depth and visible all exercised)."""
    t = 0.002 * k
    u = M * G * (1 + 0.01 * math.sin(3 * t))
    tz = (C1 * u + C2) / L2
    return (u, L3 * tz / L1 + 0.002 * math.sin(5 * t), 0.003 * math.cos(4 * t),
            tz + 0.01 * math.sin(0.5 * t))


def record(plant) -> dict:
    """Run the reference sequence on an initialised Plant; the names, hash and samples."""
    h = hashlib.sha256()
    samples = []
    for k in range(N):
        plant.set_inputs(*inputs(k))
        plant.do_step(H)
        y = plant.output_vector()
        h.update(np.ascontiguousarray(y, dtype="<f8").tobytes())
        if (k + 1) % EVERY == 0:
            samples.append([float(x).hex() for x in y])
    return {"names": list(plant.output_vector_names), "sha256": h.hexdigest(), "samples": samples}


def main() -> None:
    from fmu_plant import Plant, ensure_fmu

    fmu = ensure_fmu()
    with Plant(fmu, params={"x0": 13.0, "y0": -55.0, "z0": -55.0}) as p:
        out = record(p)
    out["recorded_with"] = {"fmu_plant": str(sys.modules["fmu_plant"].__file__),
                            "machine": platform.machine(), "system": platform.system()}
    with open(sys.argv[1], "w") as f:
        json.dump(out, f, indent=0)
        f.write("\n")


if __name__ == "__main__":
    main()
