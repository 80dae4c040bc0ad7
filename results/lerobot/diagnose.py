"""The two diagnostics quoted in README_lerobot_section.md (LeRobot venv, from the repo root):

    PYTHONPATH=src ~/.cache/ldmg/venv-lerobot/bin/python results/lerobot/diagnose.py

1. the executed actions' MSE to the held-out demonstrations (100 val windows, one draw),
   the LeRobot policy against the shipped one; 2. where 8 unguided LeRobot diagonal
   episodes go (motion per step and net displacement over their last 100 steps).
"""

import numpy as np
import torch
from ldmg.cubes.data import load_split
from ldmg.cubes.evaluation.lerobot_policy import load_lerobot_policy
from ldmg.cubes.evaluation.rollout import EvalSettings, run_cell

from ldmg.models.io import default_policy_path, load_policy

torch.set_num_threads(1)
lerobot = load_lerobot_policy("lerobot:runs/lerobot_policy/pretrained_model")
shipped = load_policy(default_policy_path())
split = load_split("data/cubes.zarr", 0.1, 0, 2, 16, 2000, action_offset=-1)
w = split.val.gather(np.arange(0, 4000, 40))
obs = torch.from_numpy(w["obs"])
truth = torch.from_numpy(w["action"])[:, 1:15]  # steps t ... t+13 (chunk t-1 ... t+14)
for name, pol in (("lerobot", lerobot), ("shipped", shipped)):
    a = pol.predict_action(obs, generator=torch.Generator().manual_seed(0))["action"][:, :14]
    print(f"{name}: MSE to the demonstrations {float(((a - truth) ** 2).mean()):.4f}")
r = run_cell(
    lerobot,
    None,
    "diagonal",
    "none",
    8,
    0,
    EvalSettings(),
    progress=False,
    record_trajectories=True,
)
for t in r.trajectories:
    d = np.linalg.norm(np.diff(t, axis=0), axis=1)
    print(
        f"steps {len(t) - 1}: px/step over the last 100 {d[-100:].mean():.2f}, "
        f"net over the last 100 {np.linalg.norm(t[-1] - t[-101]):.1f} px"
    )
