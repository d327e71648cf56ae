"""EventReplayHook and HardExampleReplayHook: rare goal events / worst-fit transitions appended to every model-fitting batch;
RandomUntilEventsHook: uniform random collection until the buffer holds a first goal event."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_grader import CausalGraph, CausalWorldModel, CausalWorldModelLoss, Node, NodeLayout
from torchrl_grader import CausalModelEnv, RandomShootingPlanner
from torchrl_grader.modules import EpsilonGreedyPlanner
from torchrl_grader.trainers import EventReplayHook, HardExampleReplayHook, RandomUntilEventsHook

LAYOUT = NodeLayout([Node("x", 1, kind="continuous"), Node("hit", 2)], [Node("a", 1, kind="continuous")])


def transitions(n, seed=0, threshold=1.9):
    """x in [-1, 1], a in [-1, 1]; ``hit`` goes 0 -> 1 when x + a > threshold (rare: ~0.3 % at 1.9)."""
    g = torch.Generator().manual_seed(seed)
    x, a = torch.rand(n, 1, generator=g) * 2 - 1, torch.rand(n, 1, generator=g) * 2 - 1
    hit = ((x + a) > threshold).long().squeeze(-1)
    eye = torch.eye(2)
    obs = torch.cat([x, eye[torch.zeros(n, dtype=torch.long)]], -1)
    nxt = torch.cat([x, eye[hit]], -1)
    return TensorDict({"observation": obs, "action": a, "next": {"observation": nxt}}, [n])


def buffer_of(data, capacity=None):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity or len(data)), batch_size=64)
    rb.extend(data)
    return rb


def test_appends_events_only_when_there_are_some():
    data = transitions(500, threshold=5.0)  # no event at all
    rb = buffer_of(data)
    hook = EventReplayHook(rb, LAYOUT, ["hit"], per_batch=8)
    hook.refresh()
    batch = rb.sample()
    assert hook.num_events == 0 and hook(batch) is batch
    data["next", "observation"][[3, 7], 1:] = torch.tensor([0.0, 1.0])
    rb = buffer_of(data)
    hook = EventReplayHook(rb, LAYOUT, ["hit"], per_batch=8)
    hook.refresh()
    out = hook(rb.sample())
    assert hook.num_events == 2 and out.shape == torch.Size([72])
    tail = out[-8:]
    assert bool(hook.event_mask(tail["observation"], tail["next", "observation"]).all())
    assert set(tail["observation"][:, 0].tolist()) <= {data["observation"][3, 0].item(), data["observation"][7, 0].item()}
    assert hook.log() == {"event_transitions": 2.0} and hook.log() is None


def test_event_index_follows_the_circular_storage():
    data = transitions(100, threshold=5.0)
    data["next", "observation"][10, 1:] = torch.tensor([0.0, 1.0])
    rb = buffer_of(data, capacity=100)
    hook = EventReplayHook(rb, LAYOUT, ["hit"], per_batch=4)
    hook.refresh()
    assert hook.num_events == 1
    rb.extend(transitions(50, seed=1, threshold=5.0))  # overwrites storage slots 0-49, the event too
    hook.refresh()
    assert hook.num_events == 0


def fit(model, rb, steps, hook=None, refresh_every=None, lr=3e-3):
    loss_fn = CausalWorldModelLoss(model)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for step in range(steps):
        if hook is not None and refresh_every and step % refresh_every == 0:
            hook.refresh()
        batch = rb.sample()
        if hook is not None:
            batch = hook(batch)
        losses = loss_fn(batch)
        opt.zero_grad()
        sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
        opt.step()
    return model


def test_replayed_events_make_the_model_predict_a_rare_event():
    """4000 transitions with a handful of events: a model fitted on uniform batches predicts 'no hit'
    on the event contexts, the same model fitted with the events replayed predicts the hit there."""
    train, test = transitions(4000, seed=0), transitions(20000, seed=1)
    rb = buffer_of(train)
    events = int(EventReplayHook(rb, LAYOUT, ["hit"]).event_mask(train["observation"], train["next", "observation"]).sum())
    assert 3 <= events <= 40
    test_events = test[test["next", "observation"][:, 2] == 1]
    assert len(test_events) > 10
    p_hit = {}
    for per_batch in (0, 16):
        torch.manual_seed(0)
        model = CausalWorldModel(LAYOUT, CausalGraph.full(LAYOUT), hidden_size=16)
        loss_fn = CausalWorldModelLoss(model)
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        hook = EventReplayHook(rb, LAYOUT, ["hit"], per_batch=per_batch or 1)
        hook.refresh()
        for _ in range(150):
            batch = rb.sample()
            if per_batch:
                batch = hook(batch)
            losses = loss_fn(batch)
            opt.zero_grad()
            sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
            opt.step()
        with torch.no_grad():
            params = model.forward_params(test_events["observation"], test_events["action"])
        p_hit[per_batch] = float(params[:, 1, :2].softmax(-1)[:, 1].mean())
    assert p_hit[0] < 0.2 and p_hit[16] > 0.5, p_hit


@pytest.mark.parametrize("kwargs, match", [
    (dict(nodes=["nope"]), "state nodes"),
    (dict(nodes=[]), "state nodes"),
    (dict(nodes=["x"]), "categorical"),
    (dict(nodes=["hit"], per_batch=0), "per_batch"),
    (dict(nodes=["hit"], per_batch=2.5), "per_batch"),
])
def test_bad_arguments(kwargs, match):
    rb = buffer_of(transitions(10))
    nodes = kwargs.pop("nodes")
    with pytest.raises(ValueError, match=match):
        EventReplayHook(rb, LAYOUT, nodes, **kwargs)
    with pytest.raises(TypeError, match="NodeLayout"):
        EventReplayHook(rb, "layout", ["hit"])


def test_hard_example_pool_holds_each_nodes_worst_fit_transitions():
    """per_node=1 after a short fit: the pool is the x-jump (worst for x) and the hit (worst for
    'hit'), found by their loss alone; the appended transitions come from the pool only."""
    data = transitions(600, threshold=5.0)
    data["next", "observation"][5, 0] = 3.0  # x jumps (x' = x elsewhere)
    data["next", "observation"][9, 1:] = torch.tensor([0.0, 1.0])  # the only hit
    rb = buffer_of(data)
    torch.manual_seed(0)
    model = fit(CausalWorldModel(LAYOUT, CausalGraph.full(LAYOUT), hidden_size=16), rb, 100)
    hook = HardExampleReplayHook(rb, CausalWorldModelLoss(model), per_batch=6, per_node=1, chunk=128)
    hook.refresh()
    assert hook.pool.tolist() == [5, 9]
    out = hook(rb.sample())
    assert out.shape == torch.Size([70])
    assert set(out["observation"][-6:, 0].tolist()) <= {data["observation"][5, 0].item(), data["observation"][9, 0].item()}
    assert hook.log() == {"hard_transitions": 2.0} and hook.log() is None
    # the pool follows the model: per_node=3 keeps three per node
    hook3 = HardExampleReplayHook(rb, CausalWorldModelLoss(model), per_node=3)
    hook3.refresh()
    assert {5, 9} <= set(hook3.pool.tolist()) and len(hook3.pool) <= 6


class _Both:
    """Both hooks in the recipe's order (event replay, then hard examples)."""

    def __init__(self, *hooks):
        self.hooks = hooks

    def refresh(self):
        for h in self.hooks:
            h.refresh()

    def __call__(self, batch):
        for h in self.hooks:
            batch = h(batch)
        return batch


def test_hard_examples_correct_the_overgeneralised_event_and_find_it_unaided():
    """The learning data of the EventReplayHook test (hit when x + a > 1.9), 600 steps, refresh
    every 25. Event replay alone overgeneralises: the *near misses* (1.6 < x + a <= 1.9, no hit) get
    a high hit probability (measured 0.37). Adding the worst-fit transitions (which include those
    near misses once the model predicts a hit there) lowers it (0.16) and keeps the events (0.82).
    Hard examples alone, not told which node is the goal, raise the hit probability on the events
    from 0.002 (uniform batches) to 0.48."""
    train, test = transitions(4000, seed=0), transitions(20000, seed=1)
    hit = test["next", "observation"][:, 2] == 1
    near = ((test["observation"][:, 0] + test["action"][:, 0]) > 1.6) & ~hit
    assert hit.sum() > 10 and near.sum() > 100
    rb = buffer_of(train)
    p = {}
    for name in ("uniform", "hard", "event", "event+hard"):
        torch.manual_seed(0)
        model = CausalWorldModel(LAYOUT, CausalGraph.full(LAYOUT), hidden_size=16)
        hooks = []
        if "event" in name:
            hooks.append(EventReplayHook(rb, LAYOUT, ["hit"], per_batch=16))
        if "hard" in name:
            hooks.append(HardExampleReplayHook(rb, CausalWorldModelLoss(model), per_batch=16, per_node=16))
        fit(model, rb, 600, _Both(*hooks) if hooks else None, refresh_every=25)
        with torch.no_grad():
            prob = model.forward_params(test["observation"], test["action"])[:, 1, :2].softmax(-1)[:, 1]
        p[name] = (float(prob[hit].mean()), float(prob[near].mean()))
    assert p["uniform"][0] < 0.05 and p["hard"][0] > 0.2, p
    assert p["event"][1] > 0.25 and p["event+hard"][1] < 0.7 * p["event"][1], p
    assert p["event+hard"][0] > 0.6, p


def test_hard_example_bad_arguments():
    rb = buffer_of(transitions(10))
    loss = CausalWorldModelLoss(CausalWorldModel(LAYOUT, CausalGraph.full(LAYOUT), hidden_size=4))
    with pytest.raises(TypeError, match="CausalWorldModelLoss"):
        HardExampleReplayHook(rb, loss.world_model)
    for kwargs, match in ((dict(per_batch=0), "per_batch"), (dict(per_node=0), "per_node"),
                          (dict(chunk=1.5), "chunk"), (dict(per_node=True), "per_node")):
        with pytest.raises(ValueError, match=match):
            HardExampleReplayHook(rb, loss, **kwargs)
    empty = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=4)
    hook = HardExampleReplayHook(empty, loss)
    hook.refresh()
    assert hook.pool.numel() == 0


def _gated_policy(eps=0.3):
    env = CausalModelEnv(CausalWorldModel(LAYOUT, CausalGraph.full(LAYOUT), hidden_size=4),
                         action_spec=Bounded(-1.0, 1.0, shape=(1,)), goal_nodes=["hit"])
    return EpsilonGreedyPlanner(RandomShootingPlanner(env, 2, 8), eps=eps)


def test_random_until_events_gates_epsilon_on_the_buffers_event_count():
    policy = _gated_policy(0.3)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(40), batch_size=8)
    hook = RandomUntilEventsHook(policy, rb, LAYOUT, ["hit"], min_events=2)
    assert policy.eps == 1.0 and hook.num_events == 0  # empty buffer: random from the first step
    quiet = transitions(30, threshold=5.0)
    rb.extend(quiet)
    hook()
    assert policy.eps == 1.0 and hook.num_events == 0
    one = transitions(5, threshold=5.0)
    one["next", "observation"][2, 1:] = torch.tensor([0.0, 1.0])
    rb.extend(one)
    hook()
    assert policy.eps == 1.0 and hook.num_events == 1  # below min_events
    rb.extend(one)
    hook()
    assert policy.eps == 0.3 and hook.num_events == 2  # the policy's own epsilon restored
    assert hook.log() == {"explore_eps": 0.3} and hook.log() is None
    # a resumed hook carries the epsilon in force
    other = _gated_policy(0.3)
    fresh = RandomUntilEventsHook(other, TensorDictReplayBuffer(storage=LazyTensorStorage(4)), LAYOUT, ["hit"])
    assert other.eps == 1.0
    fresh.load_state_dict(hook.state_dict())
    assert other.eps == 0.3 and fresh.num_events == 2
    # the circular storage drops the events: random again
    rb.extend(transitions(40, threshold=5.0))
    hook()
    assert policy.eps == 1.0 and hook.num_events == 0


def test_gated_policy_never_plans_while_random(monkeypatch):
    policy = _gated_policy(0.0)  # would always plan
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2)
    RandomUntilEventsHook(policy, rb, LAYOUT, ["hit"])
    calls = []
    monkeypatch.setattr(policy.planner, "forward", lambda td: calls.append(td) or td)
    td = TensorDict({"observation": transitions(16)["observation"]}, [16])
    actions = policy(td)["action"]
    assert not calls and actions.shape == (16, 1) and actions.std() > 0.2  # uniform in [-1, 1]: std 0.58


def test_random_until_events_bad_arguments():
    rb = buffer_of(transitions(10))
    with pytest.raises(TypeError, match="eps"):
        RandomUntilEventsHook(object(), rb, LAYOUT, ["hit"])
    for kwargs, match in ((dict(min_events=0), "min_events"), (dict(min_events=True), "min_events"),
                          (dict(min_events=1.5), "min_events")):
        with pytest.raises(ValueError, match=match):
            RandomUntilEventsHook(_gated_policy(), rb, LAYOUT, ["hit"], **kwargs)
    with pytest.raises(ValueError, match="state nodes"):
        RandomUntilEventsHook(_gated_policy(), rb, LAYOUT, ["nope"])
    with pytest.raises(ValueError, match="categorical"):
        RandomUntilEventsHook(_gated_policy(), rb, LAYOUT, ["x"])
