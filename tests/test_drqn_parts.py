"""Dec-HDRQN's parts (issue 28): recurrent per-agent Q-networks, CERTs, the masked sequence loss
and scheduled hysteresis."""

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.modules import QValueModule, set_recurrent_mode
from torchrl.objectives import HardUpdate

from hysteretic_torchrl.data import CERTReplayBuffer, cert, cert_batch
from hysteretic_torchrl.envs.capture_target import CaptureTargetEnv
from hysteretic_torchrl.modules import MultiAgentRecurrentQNet, make_recurrent_q_network
from hysteretic_torchrl.objectives import HysteresisSchedule, HystereticDQNLoss

N_AGENTS, N_FEATURES, N_ACTIONS, HIDDEN = 2, 3, 4, 5
HKEY = ("agents", "recurrent_state")


# -- a reference: each agent's network step by step with torch.nn cells -------------------------
def cells(net: MultiAgentRecurrentQNet) -> list[nn.RNNCellBase]:
    """A plain torch.nn cell per agent network, with its RNN's weights."""
    out = []
    for module in net.rnns:
        rnn = module.gru if net.cell == "gru" else module.lstm
        cell = (nn.GRUCell if net.cell == "gru" else nn.LSTMCell)(HIDDEN, HIDDEN)
        with torch.no_grad():
            for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
                getattr(cell, name).copy_(getattr(rnn, name + "_l0"))
        out.append(cell)
    return out


def reference_q(net, obs, is_init, h0=None):
    """Q-values [B, T, n, A] of ``obs`` [B, T, n, F]: a loop over agents and steps, the hidden
    state zeroed where ``is_init`` [B, T, 1] is set and ``h0`` [B, n, H] (or zeros) at t=0."""
    batch, steps = obs.shape[:2]
    plain = cells(net)
    values = torch.zeros(batch, steps, N_AGENTS, net.n_actions)
    for i in range(N_AGENTS):
        j = 0 if net.share_params else i
        h = torch.zeros(batch, HIDDEN) if h0 is None else h0[:, i]
        c = torch.zeros(batch, HIDDEN)
        for t in range(steps):
            x = obs[:, t, i]
            if net.share_params:
                x = torch.cat(
                    [x, nn.functional.one_hot(torch.tensor(i), N_AGENTS).expand(batch, -1)], -1
                )
            reset = is_init[:, t] if t > 0 or h0 is None else torch.zeros_like(is_init[:, t])
            h, c = torch.where(reset, 0, h), torch.where(reset, 0, c)
            x = net.encoders[j](x)
            if net.cell == "gru":
                h = plain[j](x, h)
            else:
                h, c = plain[j](x, (h, c))
            values[:, t, i] = net.heads[j](h)
    return values


def sequence(batch=3, steps=6, seed=0, resets=True):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, steps, N_AGENTS, N_FEATURES, generator=g)
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    if resets:
        is_init[0, 3] = is_init[1, 1] = is_init[1, 4] = True
    return obs, is_init


NETS = pytest.mark.parametrize(
    "cell, share", [("gru", False), ("gru", True), ("lstm", False), ("lstm", True)]
)


@NETS
def test_step_mode_equals_per_agent_cells(cell, share):
    torch.manual_seed(0)
    net = MultiAgentRecurrentQNet(
        N_AGENTS, N_FEATURES, N_ACTIONS, HIDDEN, cell=cell, share_params=share
    )
    obs, is_init = sequence()
    expected = reference_q(net, obs, is_init)
    td = TensorDict({"is_init": is_init[:, 0]}, [3])
    for t in range(obs.shape[1]):
        td["agents", "features"], td["is_init"] = obs[:, t], is_init[:, t]
        net(td)
        torch.testing.assert_close(td["agents", "action_value"], expected[:, t])
        for key in net.hidden_keys:  # the rollout's step_mdp: next hidden -> hidden
            td[key] = td[("next", *key)]
    assert len(net.rnns) == (1 if share else N_AGENTS)


@NETS
@pytest.mark.parametrize("stored_h0", [False, True])
def test_recurrent_mode_equals_per_agent_cells_with_resets(cell, share, stored_h0):
    torch.manual_seed(1)
    net = MultiAgentRecurrentQNet(
        N_AGENTS, N_FEATURES, N_ACTIONS, HIDDEN, cell=cell, share_params=share
    )
    obs, is_init = sequence()
    td = TensorDict({("agents", "features"): obs, "is_init": is_init}, [3, 6])
    h0 = None
    if stored_h0:  # a slice starting mid-episode: the stored state at t=0, zeros at resets
        is_init[2, 0] = False
        h0 = torch.randn(3, N_AGENTS, HIDDEN)
        for key in net.hidden_keys:
            h = torch.zeros(3, 6, N_AGENTS, 1, HIDDEN)
            h[:, 0, :, 0] = h0
            td[key] = h
        if cell == "lstm":  # the reference starts c at zero
            td[net.hidden_keys[1]] = torch.zeros(3, 6, N_AGENTS, 1, HIDDEN)
    with set_recurrent_mode(True):
        net(td)
    torch.testing.assert_close(td["agents", "action_value"], reference_q(net, obs, is_init, h0))


def test_separate_parameters_and_agent_ids():
    obs = torch.ones(1, N_AGENTS, N_FEATURES)
    td = TensorDict(
        {("agents", "features"): obs, "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1]
    )
    for share in (False, True):
        torch.manual_seed(0)
        q = MultiAgentRecurrentQNet(N_AGENTS, N_FEATURES, N_ACTIONS, HIDDEN, share_params=share)(
            td.clone()
        )["agents", "action_value"]
        assert not torch.allclose(q[0, 0], q[0, 1])  # own weights, or own id
    with pytest.raises(KeyError, match="InitTracker"):
        MultiAgentRecurrentQNet(N_AGENTS, N_FEATURES, N_ACTIONS)(td.exclude("is_init"))
    with pytest.raises(ValueError, match="n_agents"):
        MultiAgentRecurrentQNet(3, N_FEATURES, N_ACTIONS)(td)


def rollout(steps=30, n_envs=3, seed=0, max_steps=7):
    torch.manual_seed(seed)
    actor = make_recurrent_q_network(N_AGENTS, 4, 5, hidden=HIDDEN)
    env = TransformedEnv(
        CaptureTargetEnv(batch_size=(n_envs,), seed=seed, max_steps=max_steps), InitTracker()
    )
    env.append_transform(actor[0].make_tensordict_primer())
    with torch.no_grad():
        data = env.rollout(steps, actor, break_when_any_done=False)
    return actor, data


def test_rollout_with_primer_matches_recurrent_mode():
    actor, data = rollout()
    assert data["is_init"][:, 0].all() and data["is_init"][:, 1:].any()  # resets mid-rollout
    assert (data["agents", "recurrent_state"][data["is_init"].squeeze(-1)] == 0).all()
    replay = data.select(("agents", "features"), "is_init", *[HKEY]).clone()
    with torch.no_grad(), set_recurrent_mode(True):
        actor(replay)
    torch.testing.assert_close(replay["agents", "action_value"], data["agents", "action_value"])


# -- CERTs ----------------------------------------------------------------------------------------
def episodes(lengths, n_rows=1):
    """Joint steps [n_rows, T] whose features name (episode, t, agent) for every agent."""
    ep = torch.cat([torch.full((n,), k) for k, n in enumerate(lengths)])
    t = torch.cat([torch.arange(n) for n in lengths])
    done = torch.cat([torch.arange(n) == n - 1 for n in lengths]).unsqueeze(-1)
    agent = torch.arange(N_AGENTS).float()
    features = torch.stack(
        [
            ep[:, None].float().expand(-1, N_AGENTS),
            t[:, None].float().expand(-1, N_AGENTS),
            agent.expand(len(t), -1),
        ],
        -1,
    )
    data = TensorDict(
        {
            ("agents", "features"): features,
            "is_init": (t == 0).unsqueeze(-1),
            ("next", "done"): done,
            ("next", "terminated"): done.clone(),
            HKEY: torch.ones(len(t), N_AGENTS, 1, HIDDEN),
        },
        [len(t)],
    )
    return data.reshape(n_rows, -1)


@pytest.mark.parametrize("burn_in", [0, 2])
def test_cert_slices_are_aligned_masked_and_within_episodes(burn_in):
    torch.manual_seed(0)
    tau, n_slices = 4, 16
    rb = CERTReplayBuffer(1000, tau, n_slices, burn_in=burn_in, zero_start_keys=[HKEY])
    rb.extend(episodes([3, 9, 2, 6, 11, 1, 5, 7], n_rows=2))  # rows of 22 steps: one episode cut
    seen_short = False
    for _ in range(20):
        batch = rb.sample()
        L = burn_in + tau
        assert batch.shape == (n_slices, L)
        f = batch["agents", "features"]
        valid = f.new_zeros(n_slices, L, dtype=torch.bool)
        lengths = (batch["next", "truncated"].squeeze(-1).cumsum(1) == 0).sum(1) + 1
        valid = torch.arange(L) < lengths[:, None]
        # Aligned: every agent's entry of a joint step is the same (episode, t), its own agent.
        assert (f[..., 0] == f[..., :1, 0]).all() and (f[..., 1] == f[..., :1, 1]).all()
        assert (f[..., 2][valid] == torch.arange(N_AGENTS).float()).all()
        # One episode per slice, consecutive steps.
        ep, t = f[..., 0, 0], f[..., 0, 1]
        assert ((ep == ep[:, :1]) | ~valid).all()
        assert ((t[:, 1:] == t[:, :-1] + 1) | ~valid[:, 1:]).all()
        # The mask: real steps past the burn-in; padding zero and never an episode start.
        assert torch.equal(batch["mask"], valid & (torch.arange(L) >= burn_in))
        assert (f[~valid] == 0).all() and not batch["is_init"][~valid].any()
        # Resets: every slice starts the recurrence, episode starts are kept, zero start state.
        is_init = batch["is_init"].squeeze(-1)
        assert is_init[:, 0].all() and torch.equal(is_init[:, 1:], (t[:, 1:] == 0) & valid[:, 1:])
        assert not is_init[:, 1:].any()  # no slice crosses into a new episode
        assert (batch[HKEY][:, 0] == 0).all() and (batch[HKEY][:, 1:][valid[:, 1:]] == 1).all()
        seen_short |= bool((lengths < L).any())
    assert seen_short  # short episodes (and cut rows) do give padded slices


@pytest.mark.skipif(not cert.BATCH_TIME, reason="torchrl 0.14's SliceSampler has one layout")
def test_both_layouts_of_torchrl_015_give_the_same_batches_and_ours_no_warning():
    data = episodes([3, 9, 2, 6, 11, 1, 5, 7], n_rows=2)
    batches = {}
    for layout in ("batch_time", "flat"):
        torch.manual_seed(0)
        rb = CERTReplayBuffer(1000, 4, 16, burn_in=2, zero_start_keys=[HKEY], output_layout=layout)
        rb.extend(data)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            batches[layout] = [rb.sample() for _ in range(10)]
        said = [str(w.message) for w in caught if "short flat batch" in str(w.message)]
        assert bool(said) == (layout == "flat")  # the default layout is the quiet one
    for ours, flat in zip(batches["batch_time"], batches["flat"], strict=True):
        assert set(ours.keys(True, True)) == set(flat.keys(True, True))
        for key in ours.keys(True, True):
            assert ours[key].dtype == flat[key].dtype and torch.equal(ours[key], flat[key]), key


def test_cert_batch_layout_by_hand():
    ends = torch.tensor([0, 1, 0, 0, 1, 1], dtype=torch.bool).unsqueeze(-1)
    flat = TensorDict({"x": torch.arange(1, 7), ("next", "truncated"): ends}, [6])
    out = cert_batch(flat, n_slices=3, slice_len=3)
    assert out["x"].tolist() == [[1, 2, 0], [3, 4, 5], [6, 0, 0]]
    assert out["mask"].tolist() == [[True, True, False], [True] * 3, [True, False, False]]
    with pytest.raises(ValueError, match="burn_in"):
        cert_batch(flat, 3, 3, burn_in=3)


# -- the loss on sequences ------------------------------------------------------------------------
def sequence_batch(seed=0, batch=3, steps=6):
    g = torch.Generator().manual_seed(seed)
    obs, is_init = sequence(batch, steps, seed, resets=False)
    next_obs = torch.cat([obs[:, 1:], torch.randn(batch, 1, N_AGENTS, N_FEATURES, generator=g)], 1)
    terminated = torch.zeros(batch, steps, 1, dtype=torch.bool)
    terminated[0, 3] = True  # row 0 ends at t=3: padding after
    mask = torch.ones(batch, steps, dtype=torch.bool)
    mask[0, 4:] = False
    mask[2, :2] = False  # a burn-in
    return TensorDict(
        {
            ("agents", "features"): obs,
            "is_init": is_init,
            "mask": mask,
            ("agents", "action"): torch.randint(N_ACTIONS, (batch, steps, N_AGENTS), generator=g),
            ("next", "agents", "features"): next_obs,
            ("next", "reward"): torch.randn(batch, steps, 1, generator=g),
            ("next", "terminated"): terminated,
            ("next", "done"): terminated.clone(),
        },
        [batch, steps],
    )


def make_loss(double_dqn=False, reduction=None, seed=0, **kwargs):
    torch.manual_seed(seed)
    actor = make_recurrent_q_network(N_AGENTS, N_FEATURES, N_ACTIONS, HIDDEN, **kwargs)
    loss = HystereticDQNLoss(
        actor,
        alpha=1.0,
        beta=0.3,
        delay_value=True,
        double_dqn=double_dqn,
        action_space=Categorical(N_ACTIONS, shape=(N_AGENTS,)),
        reduction=reduction,
    )
    loss.set_keys(**HystereticDQNLoss.group_keys("agents"))
    loss.make_value_estimator(gamma=0.9)
    with torch.no_grad():  # a target network that differs from the online one
        loss.target_value_network_params.apply(lambda p: p.add_(0.1 * torch.randn_like(p)))
    return loss


@pytest.mark.parametrize("double_dqn", [False, True])
@pytest.mark.parametrize("cell", ["gru", "lstm"])
def test_sequence_loss_equals_hand_computation(double_dqn, cell):
    loss = make_loss(double_dqn, cell=cell)
    td = sequence_batch()
    out = loss(td.clone())["loss"]
    net = loss.value_network[0]
    obs, is_init = td["agents", "features"], td["is_init"]
    # The unrolled slice [o_0, o'_0, ..., o'_{T-1}]: Q after each step's next observation.
    unrolled = torch.cat([obs[:, :1], td["next", "agents", "features"]], 1)
    init = torch.cat([is_init[:, :1], torch.zeros_like(is_init)], 1)
    with torch.no_grad():
        q = reference_q(net, obs, is_init)
        online_next = reference_q(net, unrolled, init)[:, 1:]
        with loss.target_value_network_params.to_module(loss.value_network):
            target_next = reference_q(net, unrolled, init)[:, 1:]
    if double_dqn:
        next_v = target_next.gather(-1, online_next.argmax(-1, keepdim=True)).squeeze(-1)
    else:
        next_v = target_next.max(-1).values
    not_term = (~td["next", "terminated"]).float()
    target = td["next", "reward"] + 0.9 * not_term * next_v  # [B, T, n]
    pred = q.gather(-1, td["agents", "action"].unsqueeze(-1)).squeeze(-1)
    delta = target - pred
    elementwise = torch.where(delta >= 0, 1.0, 0.3) * delta**2
    mask = td["mask"].unsqueeze(-1).expand_as(elementwise)
    torch.testing.assert_close(out, elementwise[mask].mean())


def test_zero_mask_gives_zero_loss_and_gradients():
    loss = make_loss(double_dqn=True)
    td = sequence_batch()
    td["mask"] = torch.zeros_like(td["mask"])
    value = loss(td)["loss"]
    value.backward()
    assert value.item() == 0.0
    grads = [p.grad for p in loss.value_network.parameters() if p.grad is not None]
    assert grads and all((g == 0).all() for g in grads)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_padded_steps_change_nothing(reduction):
    td = sequence_batch()
    td["mask"][:, 4:] = False  # every row: 4 real steps, then padding
    garbage = td.clone()
    g = torch.Generator().manual_seed(5)
    for key in [("agents", "features"), ("next", "agents", "features"), ("next", "reward")]:
        garbage[key][:, 4:] = 100 * torch.randn(garbage[key][:, 4:].shape, generator=g)
    garbage["agents", "action"][:, 4:] = 0
    truncated = td[:, :4].clone()
    results = []
    for data in (td, garbage, truncated):
        loss = make_loss(double_dqn=True, reduction=reduction)
        value = loss(data.clone())["loss"]
        value.backward()
        results.append((value.detach(), [p.grad.clone() for p in loss.value_network.parameters()]))
    for value, grads in results[1:]:
        torch.testing.assert_close(value, results[0][0])
        for g1, g0 in zip(grads, results[0][1], strict=True):
            torch.testing.assert_close(g1, g0)


def test_mask_key_is_settable_and_flat_batches_are_masked_too():
    td = sequence_batch()
    loss = make_loss()
    reference = loss(td.clone())["loss"]
    loss.set_keys(mask="valid")
    renamed = td.clone().rename_key_("mask", "valid")
    torch.testing.assert_close(loss(renamed)["loss"], reference)
    # A feed-forward network on a flat batch with a mask: the mean over its unmasked elements.
    flat = td[:, 0].clone()
    flat["mask"][:2] = torch.tensor([False, True])

    def linear_loss(reduction=None):
        torch.manual_seed(0)
        net = TensorDictModule(
            nn.Linear(N_FEATURES, N_ACTIONS), [("agents", "features")], [("agents", "action_value")]
        )
        qvalue = QValueModule(
            action_space="categorical",
            action_value_key=("agents", "action_value"),
            out_keys=[("agents", k) for k in ("action", "action_value", "chosen_action_value")],
        )
        loss = HystereticDQNLoss(
            TensorDictSequential(net, qvalue),
            beta=0.3,
            reduction=reduction,
            action_space=Categorical(N_ACTIONS, shape=(N_AGENTS,)),
        )
        loss.set_keys(**HystereticDQNLoss.group_keys("agents"))
        loss.make_value_estimator(gamma=0.9)
        return loss

    elementwise = linear_loss("none")(flat.exclude("mask"))["loss"]
    assert elementwise.shape == (3, N_AGENTS)
    expected = elementwise[flat["mask"]].mean()
    torch.testing.assert_close(linear_loss()(flat)["loss"], expected)


def test_double_dqn_target_network_training_from_cert_batches():
    """Rollouts of the capture-target env with the recurrent actor -> CERT slices -> the loss
    with a target network and double DQN: finite, nonzero gradients, and HardUpdate works."""
    actor, data = rollout(steps=24)
    rb = CERTReplayBuffer(1000, tau=4, n_slices=8, burn_in=2, zero_start_keys=[HKEY])
    rb.extend(data)
    loss = HystereticDQNLoss(
        actor,
        alpha=1.0,
        beta=0.2,
        delay_value=True,
        double_dqn=True,
        action_space=Categorical(5, shape=(N_AGENTS,)),
    )
    loss.set_keys(**HystereticDQNLoss.group_keys("agents"))
    loss.make_value_estimator(gamma=0.95)
    updater = HardUpdate(loss, value_network_update_interval=1)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for _ in range(3):
        value = loss(rb.sample())["loss"]
        optim.zero_grad()
        value.backward()
        grads = torch.cat([p.grad.flatten() for p in loss.value_network.parameters()])
        assert torch.isfinite(grads).all() and grads.abs().sum() > 0
        optim.step()
        updater.step()


# -- scheduled hysteresis -------------------------------------------------------------------------
def test_hysteresis_schedule_values():
    loss = HystereticDQNLoss(
        nn.Linear(1, 3), beta=torch.full((2, 1), 0.5), action_space="categorical"
    )
    schedule = HysteresisSchedule(loss, 0.1, 0.5, frames=100)
    assert torch.allclose(loss.beta, torch.full((2, 1), 0.1))
    for frames, expected in [(25, 0.2), (25, 0.3), (50, 0.5), (1000, 0.5)]:
        schedule.step(frames)
        torch.testing.assert_close(loss.beta, torch.full((2, 1), expected))
    assert schedule.value(0) == pytest.approx(0.1) and schedule.value(50) == pytest.approx(0.3)
    # Dec-HDRQN's ratio h from 0.2 to 0.4 over 200K steps: beta = h**2.
    ratio = HysteresisSchedule(loss, 0.2, 0.4, frames=200_000, ratio=True)
    assert [ratio.value(f) for f in (0, 100_000, 200_000, 400_000)] == pytest.approx(
        [0.04, 0.09, 0.16, 0.16]
    )
    with pytest.raises(ValueError, match="frames"):
        HysteresisSchedule(loss, 0.1, 0.2, frames=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cert_and_sequence_loss_on_cuda_match_cpu():
    values = []
    for device in ("cpu", "cuda"):
        loss = make_loss(double_dqn=True).to(device)
        td = sequence_batch().to(device)
        flat = td.reshape(-1)
        flat["next", "truncated"] = torch.zeros(18, 1, dtype=torch.bool, device=device)
        flat["next", "truncated"][5::6] = True
        batch = cert_batch(flat.exclude("mask"), n_slices=3, slice_len=6)
        batch["mask"] = td["mask"]
        values.append(loss(batch)["loss"].cpu())
    torch.testing.assert_close(values[1], values[0], rtol=1e-4, atol=1e-5)


def test_the_primer_gives_the_agents_group_its_agent_dim_so_a_default_collector_runs():
    """The hidden states live in the ("agents",) group: the primer's spec must give that group
    [*batch, n_agents], or a Collector's preallocated rollout (use_buffers, its default)
    cannot take the steps."""
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, InitTracker, TransformedEnv

    from hysteretic_torchrl.envs import CaptureTargetEnv

    net = make_recurrent_q_network(2, 4, 5, hidden=8)
    env = CaptureTargetEnv(grid=3, batch_size=(4,), seed=0)
    env = TransformedEnv(env, Compose(InitTracker(), net[0].make_tensordict_primer()))
    assert env.fake_tensordict()["agents"].batch_size == torch.Size([4, 2])
    collector = Collector(env, net, frames_per_batch=12, total_frames=24)
    batches = [batch["agents"].batch_size for batch in collector]
    collector.shutdown()
    assert batches == [torch.Size([4, 3, 2])] * 2
