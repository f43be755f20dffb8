"""The robustness table's perturbations (deploy.transfer --perturb): each reaches the simulation it names, the
planner's plan unchanged, and changes how the same plan executes."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import EnvConfig
from deploy.simulate import parse_settings, sim_options
from deploy.transfer import PERTURBATIONS
from deploy.transfer import main as transfer_main
from physics.executor import Simulation, execute_plan
from physics.model import PhysicsConfig, field_xml
from tests.test_physics import _greedy_plan


@pytest.fixture(scope="module")
def walk():
    return _greedy_plan(EnvConfig(kind="E1", n_piles=600), seed=4, max_steps=40)


def test_pile_noise_moves_each_top_within_its_bound():
    piles = np.column_stack([np.linspace(0, 1, 50), np.zeros(50), np.full(50, 0.02)])
    plain, _ = field_xml(piles, 0.012, PhysicsConfig(), 0.5)
    noisy, _ = field_xml(piles, 0.012, PhysicsConfig(pile_height_noise=0.003), 0.5)
    assert plain != noisy

    def tops(xml):  # each pile cylinder's top: its centre z plus its half height
        out = []
        for line in xml.splitlines():
            if 'name="pile' in line:
                half = float(line.split('size="')[1].split()[1].rstrip('"'))
                z = float(line.split('pos="')[1].split('"')[0].split()[2])
                out.append(z + half)
        return np.array(out)

    shift = tops(noisy) - tops(plain)
    assert np.abs(shift).max() <= 0.003 + 1e-9 and np.abs(shift).max() > 0.002 and np.std(shift) > 0.001


@pytest.mark.parametrize("name", sorted(PERTURBATIONS))
def test_each_perturbation_reaches_the_simulation_and_changes_the_execution(walk, name):
    plan, piles, _ = walk
    settings = sim_options(parse_settings(list(PERTURBATIONS[name])))
    sim = Simulation(plan, piles, **{k: v for k, v in settings.items() if k != "tol"})
    if name == "latency+1tick":
        assert sim.ctrl.cfg.latency_ticks == 1
    base, perturbed = execute_plan(plan, piles), sim.execute()
    assert (perturbed.com_rms_mm, perturbed.slip_max_mm) != (base.com_rms_mm, base.slip_max_mm)


def test_transfer_refuses_an_unknown_perturbation(capsys):
    with pytest.raises(SystemExit):
        transfer_main(["--perturb", "gravity+10%"])
    assert "invalid choice" in capsys.readouterr().err
