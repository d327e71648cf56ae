"""EventReplayHook: rare goal events appended to every model-fitting batch."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_grader import CausalGraph, CausalWorldModel, CausalWorldModelLoss, Node, NodeLayout
from torchrl_grader.trainers import EventReplayHook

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
