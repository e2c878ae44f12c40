"""The real process: dynamics, stage cost, disturbance statistics and seeding."""
import numpy as np
import pytest
import torch

from torch_rlmpc.plant import LinearPlant, stage_cost, true_model_params


def test_disturbance_mean_and_support():
    plant = LinearPlant(num_plants=4)
    plant.reset(seed=0)
    es = []
    for _ in range(2500):
        _, _, _, _, info = plant.step(torch.zeros(4, 1, dtype=torch.float64))
        es.append(info["disturbance"])
    e = torch.cat(es)
    assert e.min() >= -0.1 and e.max() <= 0.0
    # mean -0.05, std of U[-0.1, 0] is 0.1/sqrt(12); 10^4 draws: 5 standard errors is 1.4e-3
    assert abs(float(e.mean()) + 0.05) < 5 * (0.1 / np.sqrt(12)) / np.sqrt(e.numel())
    assert torch.allclose(true_model_params()[2], torch.tensor([-0.05, 0.0], dtype=torch.float64))


def test_dynamics_are_the_true_model_plus_disturbance():
    plant = LinearPlant(num_plants=3)
    x, _ = plant.reset(seed=1)
    A, B, _ = true_model_params()
    u = torch.tensor([[0.5], [-1.0], [0.0]], dtype=torch.float64)
    x1, cost, term, trunc, info = plant.step(u)
    expected = x @ A.T + u @ B.T
    expected[:, 0] += info["disturbance"]
    assert torch.allclose(x1, expected)
    assert torch.allclose(cost, stage_cost(x, u))
    assert not term.any() and not trunc.any()


def test_stage_cost_closed_form():
    x = torch.tensor([[0.5, 0.5], [-0.2, 0.0], [0.0, 1.5]], dtype=torch.float64)
    u = torch.tensor([[1.0], [0.0], [-0.5]], dtype=torch.float64)
    expected = torch.tensor([0.5 + 0.5, 0.04 + 100 * 0.2, 2.25 + 0.125 + 100 * 0.5], dtype=torch.float64)
    assert torch.allclose(stage_cost(x, u), expected)


def run(plant, seeds, steps=30):
    plant.reset(seed=seeds)
    xs = []
    for t in range(steps):
        u = torch.full((plant.num_plants, 1), 0.3 * np.sin(t), dtype=torch.float64)
        x, *_ = plant.step(u)
        xs.append(x)
    return torch.stack(xs, 1)


def test_seeding_is_reproducible_and_batch_equals_singles():
    seeds = [3, 7, 11]
    batch = run(LinearPlant(3), seeds)
    assert torch.equal(batch, run(LinearPlant(3), seeds))
    for r, s in enumerate(seeds):
        assert torch.equal(batch[r], run(LinearPlant(1), [s])[0])
    assert not torch.equal(batch[0], batch[1])


def test_rng_state_roundtrip():
    plant = LinearPlant(2)
    plant.reset(seed=5)
    plant.step(torch.zeros(2, 1))
    state = plant.get_rng_state()
    x_before = plant.state.clone()
    a = plant.step(torch.zeros(2, 1))[0]
    plant.set_rng_state(state)
    plant.state = x_before
    b = plant.step(torch.zeros(2, 1))[0]
    assert torch.equal(a, b)


@pytest.mark.parametrize("u,msg", [
    (torch.full((2, 1), 1.5), "[-1, 1]"),
    (torch.zeros(3, 1), "shape"),
    (torch.tensor([[float("nan")], [0.0]]), "NaN"),
])
def test_plant_rejects_bad_inputs(u, msg):
    plant = LinearPlant(2)
    plant.reset(seed=0)
    before = plant.state.clone()
    with pytest.raises(ValueError) as info:
        plant.step(u)
    assert msg in str(info.value)
    assert torch.equal(plant.state, before)


def test_step_before_reset():
    with pytest.raises(RuntimeError):
        LinearPlant(1).step(torch.zeros(1, 1))


def test_terminated_marks_the_unrecoverable_states():
    from torch_rlmpc.plant import LinearPlant
    p = LinearPlant(3)
    p.reset(seed=[0, 1, 2])
    assert abs(p.escape_limit - 2.0) < 1e-12            # u_bound |b2| / (a22 - 1) = 0.2 / 0.1
    # x_2 = 1.9 can still be pulled back with u = -1; 2.05 grows whatever u is
    p.state = torch.tensor([[0.0, 1.9], [0.0, 2.05], [0.0, -2.05]], dtype=torch.float64)
    x, _, term, trunc, _ = p.step(torch.tensor([[-1.0], [-1.0], [1.0]], dtype=torch.float64))
    assert term.tolist() == [False, True, True] and not trunc.any()
    assert x[0, 1] < 1.9 and x[1, 1] > 2.05 and x[2, 1] < -2.05
