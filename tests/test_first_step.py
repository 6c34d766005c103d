"""The first control step costs no lazy import: torch.broadcast_shapes pulls in sympy (about 0.7 s)
on its first call, so the plant, the arrays and the NMPC use a pure-Python broadcast instead."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FIRST_STEP = """
import sys, torch
from hcdrnn.control.base import Measurement
from hcdrnn.control.nmpc import NMPCProblem
from hcdrnn.control.predictors import ArrayPredictor, PlantPredictor
from hcdrnn.models import build_model
from hcdrnn.plant import default_params
from hcdrnn.plant.trajectories import paper_sinusoid

path, u = paper_sinusoid(dt=0.01), torch.full((1, 6), 6.0, dtype=torch.float64)
array = build_model("predictor_array", hp=3, member="hcdrnn", member_options={"hidden": 3})
for predictor in (ArrayPredictor(array), PlantPredictor(default_params(), hp=3)):
    problem = NMPCProblem(predictor, hp=3, solver="gauss_newton", iterations=1)
    predictor.reset(1)
    predictor.observe(Measurement(t=0.0, pose=path.pose[:1], pose_dot=path.pose_dot[:1], last_forces=u), u)
    problem.solve(path.pose[None, 1:4], u)
print("sympy" in sys.modules)
"""


def test_first_nmpc_step_does_not_import_sympy():
    out = subprocess.run([sys.executable, "-c", FIRST_STEP], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stdout + out.stderr
