"""Synthetic 'measured' trials for testing the loop on the real model: the model
run with an effect the specimen does not declare, plus measurement noise."""
from __future__ import annotations

import numpy as np

from .effects import Effect, apply_effects, apply_output_effects
from .residuals import DOFS


def synthetic_trial(simulate_table, model, effects: list[tuple[Effect, np.ndarray]], noise_deg: float = 0.5,
                    noise_mm: float = 0.3, seed: int = 0) -> dict[str, np.ndarray]:
    """``simulate_table(model) -> table``; the hidden effects are applied to the model
    (model kind) or to the table (output kind), then Gaussian noise is added to every
    kinematics column (noise_deg to angles, noise_mm to translations)."""
    rng = np.random.default_rng(seed)
    tab = apply_output_effects(simulate_table(apply_effects(model, effects)), effects)
    for d in DOFS:
        if d in tab:
            tab[d] = tab[d] + rng.normal(0.0, noise_deg if d.endswith("_deg") else noise_mm, len(tab[d]))
    return tab
