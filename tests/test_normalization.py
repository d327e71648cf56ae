"""Continuous-node normalization (``NodeWorldModelBase.set_normalization``) in every world model:
GRADER's and the baselines'."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_grader import CausalGraph, CausalWorldModel, CausalWorldModelLoss, Node, NodeLayout
from torchrl_grader.modules.baselines import (EnsembleWorldModel, ICILWorldModel, RGCNWorldModel, ScoreWorldModel,
                                              SoftMaskWorldModel)

LAYOUT = NodeLayout([Node("flag", 3), Node("pos", 2, "continuous"), Node("vel", 1, "continuous")],
                    [Node("push", 2, "continuous"), Node("mode", 2)])
KINDS = ["gru", "ensemble", "rgcn", "soft_mask", "score", "icil"]
CONT_OBS = torch.tensor([False] * 3 + [True] * 3)
CONT_ACT = torch.tensor([True, True, False, False])


def make(kind):
    torch.manual_seed(0)
    if kind == "gru":
        return CausalWorldModel(LAYOUT, CausalGraph.full(LAYOUT), hidden_size=8)
    if kind == "ensemble":
        return EnsembleWorldModel(LAYOUT, hidden_size=8, ensemble_size=3)
    if kind == "rgcn":
        return RGCNWorldModel(LAYOUT, hidden_size=8)
    if kind == "soft_mask":
        return SoftMaskWorldModel(LAYOUT, hidden_size=8)
    if kind == "score":
        return ScoreWorldModel(LAYOUT, hidden_size=8)
    return ICILWorldModel(LAYOUT, num_envs=2, hidden_size=8)


def data(n=256, scale=1.0, offset=0.0, seed=0):
    """Transitions whose continuous dims are ``offset + scale * (unit-scale values)``."""
    g = torch.Generator().manual_seed(seed)
    flag = torch.nn.functional.one_hot(torch.randint(0, 3, (n,), generator=g), 3).float()
    pos, vel = torch.randn(n, 2, generator=g), torch.randn(n, 1, generator=g)
    push = torch.rand(n, 2, generator=g) * 2 - 1
    mode = torch.nn.functional.one_hot(torch.randint(0, 2, (n,), generator=g), 2).float()
    nxt_pos, nxt_vel = pos + 0.2 * vel + 0.1 * push, vel + 0.3 * push[:, :1]
    affine = lambda x: offset + scale * x  # noqa: E731
    obs = torch.cat([flag, affine(pos), affine(vel)], -1)
    nxt = torch.cat([flag, affine(nxt_pos), affine(nxt_vel)], -1)
    act = torch.cat([affine(push), mode], -1)
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt,
                       "env_index": torch.randint(0, 2, (n,), generator=g)}, [n])


def params(model, td):
    model.eval()
    with torch.no_grad():
        return model.forward_params(td["observation"], td["action"])


@pytest.mark.parametrize("kind", KINDS)
def test_normalization_makes_every_model_equivariant_to_the_units(kind):
    # The same data in metres and in centimetres shifted by 1000: after set_normalization the network
    # sees identical inputs, so a model's means move with the units (mean' = 1000 + 100 mean) and its
    # logits do not change. Without normalization they differ wholesale.
    small, large = data(), data(scale=100.0, offset=1000.0)
    a, b = make(kind), make(kind)
    raw_a, raw_b = params(a, small), params(b, large)
    mean = a._norm_mean  # [M, O] mean entries of continuous nodes
    assert not torch.allclose(1000.0 + 100.0 * raw_a[:, mean], raw_b[:, mean], rtol=1e-3, atol=1e-2)
    for model, td in ((a, small), (b, large)):
        model.set_normalization(td["observation"], td["action"], td["next", "observation"])
        assert model.is_normalized
    pa, pb = params(a, small), params(b, large)
    assert torch.allclose(1000.0 + 100.0 * pa[:, mean], pb[:, mean], rtol=1e-4, atol=1e-2)
    logit = a.out_valid.clone()
    for j, nd in enumerate(LAYOUT.state):
        if not nd.is_categorical:
            logit[j] = False
    assert torch.allclose(pa[:, logit], pb[:, logit], atol=1e-4)


@pytest.mark.parametrize("kind", KINDS)
def test_normalized_model_predicts_the_current_value_plus_scaled_change(kind):
    # Right after normalization the networks' raw outputs are small at initialisation, so the mean
    # is near the current value (the residual), within a few change standard deviations, and (but
    # for PETS's ensemble, residual anyway) far from it without normalization at large values.
    td = data(scale=50.0, offset=500.0)
    model = make(kind)
    obs = td["observation"]
    cur = obs[:, CONT_OBS]
    before = params(model, td)[:, model._norm_mean]
    model.set_normalization(obs, td["action"], td["next", "observation"])
    after = params(model, td)[:, model._norm_mean]
    change_std = (td["next", "observation"][:, CONT_OBS] - cur).std(0)
    assert ((after - cur).abs() / change_std).median() < 5.0
    if kind != "ensemble":  # PETS's ensemble predicts a change even unnormalized
        assert ((before - cur).abs() / change_std).median() > 20.0


@pytest.mark.parametrize("kind", KINDS)
def test_normalization_state_round_trips_and_is_identity_before(kind):
    td = data(scale=10.0, offset=-40.0)
    model = make(kind)
    assert not model.is_normalized
    ref = params(model, td)
    # normalize_inputs / denormalize_params are identities before set_normalization
    obs, act = model.normalize_inputs(td["observation"], td["action"])
    assert obs is td["observation"] and act is td["action"]
    assert torch.equal(model.denormalize_params(ref, td["observation"]), ref)
    model.set_normalization(td["observation"], td["action"], td["next", "observation"])
    obs, act = model.normalize_inputs(td["observation"], td["action"])
    assert torch.allclose(obs[:, CONT_OBS].mean(0), torch.zeros(3), atol=1e-4)
    assert torch.allclose(obs[:, CONT_OBS].std(0), torch.ones(3), atol=1e-3)
    assert torch.equal(obs[:, ~CONT_OBS], td["observation"][:, ~CONT_OBS])  # one-hot blocks untouched
    assert torch.equal(act[:, ~CONT_ACT], td["action"][:, ~CONT_ACT])
    fresh = make(kind)
    fresh.load_state_dict(model.state_dict())
    assert fresh.is_normalized and torch.allclose(params(fresh, td), params(model, td))
    # a state dict saved before normalization existed (no such buffers) loads as unnormalized
    old = {k: v for k, v in make(kind).state_dict().items() if k not in model._NORMALIZATION}
    legacy = make(kind)
    legacy.load_state_dict(old)
    assert not legacy.is_normalized


@pytest.mark.parametrize("kind", ["ensemble", "rgcn", "soft_mask", "icil"])
def test_normalization_lets_baselines_fit_large_offset_dynamics(kind):
    # Positions around 1000 with changes of ~1: a short fit with normalization beats the raw model.
    train, test = data(1024, scale=1.0, offset=1000.0, seed=1), data(256, scale=1.0, offset=1000.0, seed=2)
    errors = {}
    for normalize in (False, True):
        model = make(kind)
        if normalize:
            model.set_normalization(train["observation"], train["action"], train["next", "observation"])
        loss_fn = CausalWorldModelLoss(model)
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        g = torch.Generator().manual_seed(0)
        model.train()
        for _ in range(150):
            batch = train[torch.randint(0, 1024, (128,), generator=g)]
            losses = loss_fn(batch)
            loss = sum(v for k, v in losses.items() if k.startswith("loss_"))
            opt.zero_grad()
            loss.backward()
            opt.step()
        pred = params(model, test)[:, model._norm_mean]
        errors[normalize] = (pred - test["next", "observation"][:, CONT_OBS]).pow(2).mean().sqrt().item()
    assert errors[True] < 0.5 * errors[False], errors
