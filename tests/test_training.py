"""pact_rl.training's schedule and EMA: the cosine lands at <= 1% of the peak whichever budget ends
the run (steps or minutes, summed over resumes), the EMA follows Diffusion Policy's warm-up or a
constant decay, and both resume exactly from their state_dicts."""


import pytest
import torch

from pact_rl.errors import UsageError
from pact_rl.training import EMAConfig, LandingSchedule, ema_decay, make_ema


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _opt(lr=5e-4):
    return torch.optim.AdamW([torch.nn.Parameter(torch.zeros(3))], lr=lr)


def _run(sched, opt, clock=None, dt=0.0):
    """Drive the schedule as the training loop does; the lr each update used."""
    used = []
    sched.start()
    while not sched.finished():
        used.append(opt.param_groups[0]["lr"])
        opt.step()
        if clock is not None:  # the update takes dt seconds
            clock.t += dt
        sched.step()
    return used


def test_step_limited_schedule_warms_up_and_lands_at_the_floor():
    opt = _opt()
    sched = LandingSchedule(opt, warmup_steps=10, max_steps=100, min_lr_ratio=0.01)
    used = _run(sched, opt)
    assert len(used) == 100
    assert used[:3] == pytest.approx([5e-5, 1e-4, 1.5e-4])
    assert max(used) == pytest.approx(5e-4)
    assert used[-1] == pytest.approx(5e-6, rel=1e-9)  # exactly 1% of the peak on the last update
    assert all(a >= b for a, b in zip(used[10:], used[11:]))  # decays monotonically after the warm-up


def test_time_limited_schedule_lands_before_the_step_budget():
    """A run ended by minutes long before max_steps still decays to <= 1% by its last update."""
    clock = FakeClock()
    opt = _opt()
    sched = LandingSchedule(opt, warmup_steps=5, max_steps=10_000, min_lr_ratio=0.01, time_limit_s=60.0,
                            clock=clock)
    used = _run(sched, opt, clock, dt=0.5)  # 0.5 s per step: 120 steps fit the minute
    assert 118 <= len(used) <= 121
    assert used[-1] <= 0.0101 * 5e-4
    assert used[len(used) // 2] == pytest.approx(0.5 * 5e-4, rel=0.1)  # half way through time = half way down


def test_time_budget_is_summed_over_resumes():
    clock = FakeClock()
    opt = _opt()
    sched = LandingSchedule(opt, warmup_steps=0, max_steps=10_000, min_lr_ratio=0.01, time_limit_s=10.0,
                            clock=clock)
    sched.start()
    for _ in range(10):  # 5 of the 10 seconds
        opt.step()
        clock.t += 0.5
        sched.step()
    state = sched.state_dict()
    assert state["elapsed_s"] == pytest.approx(5.0)
    clock.t += 1000.0  # time between the two invocations does not count
    opt2 = _opt()
    resumed = LandingSchedule(opt2, warmup_steps=0, max_steps=10_000, min_lr_ratio=0.01, time_limit_s=10.0,
                              clock=clock)
    resumed.load_state_dict(state)
    assert opt2.param_groups[0]["lr"] == opt.param_groups[0]["lr"]
    used = _run(resumed, opt2, clock, dt=0.5)
    assert len(used) == 10 and resumed.steps == 20
    assert used[-1] <= 0.0101 * 5e-4


def test_step_limited_resume_continues_the_same_curve():
    opt = _opt()
    straight = _run(LandingSchedule(opt, warmup_steps=3, max_steps=20, min_lr_ratio=0.01), opt)
    opt_a = _opt()
    a = LandingSchedule(opt_a, warmup_steps=3, max_steps=20, min_lr_ratio=0.01)
    first = []
    for _ in range(7):
        first.append(opt_a.param_groups[0]["lr"])
        opt_a.step(), a.step()
    opt_b = _opt()
    b = LandingSchedule(opt_b, warmup_steps=3, max_steps=20, min_lr_ratio=0.01)
    b.load_state_dict(a.state_dict())
    assert first + _run(b, opt_b) == straight


def test_schedule_refuses_bad_settings():
    with pytest.raises(UsageError, match="optim.min_lr_ratio"):
        LandingSchedule(_opt(), warmup_steps=0, max_steps=10, min_lr_ratio=1.5)
    with pytest.raises(UsageError, match="train.time_limit_min"):
        LandingSchedule(_opt(), warmup_steps=0, max_steps=10, min_lr_ratio=0.01, time_limit_s=0)


def test_ema_decay_follows_diffusion_policy_warmup_and_constant():
    warm = EMAConfig()
    assert ema_decay(0, warm) == 0.0  # the first update copies
    assert ema_decay(1, warm) == 0.0
    assert ema_decay(100, warm) == pytest.approx(1 - 100 ** -0.75)
    assert ema_decay(10 ** 9, warm) == 0.9999  # capped
    const = EMAConfig(kind="constant", decay=0.99)
    assert ema_decay(1, const) == ema_decay(500, const) == 0.99
    with pytest.raises(UsageError, match="ema.kind"):
        EMAConfig(kind="polyak")
    with pytest.raises(UsageError, match="ema.decay"):
        EMAConfig(decay=1.0)
    assert make_ema(torch.nn.Linear(2, 2), EMAConfig(kind="off")) is None


def test_ema_averages_and_resumes_exactly():
    torch.manual_seed(0)
    net = torch.nn.Linear(4, 3)
    cfg = EMAConfig(kind="warmup", power=0.75)
    ema = make_ema(net, cfg)
    expected = {k: v.clone() for k, v in net.state_dict().items()}
    history = []
    for i in range(6):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        history.append({k: v.clone() for k, v in net.state_dict().items()})
        ema.update_parameters(net)
        d = ema_decay(i, cfg)
        expected = {k: d * expected[k] + (1 - d) * history[-1][k] for k in expected}
        if i == 2:
            saved = {k: v.clone() for k, v in ema.state_dict().items()}
    for k, v in ema.module.state_dict().items():
        torch.testing.assert_close(v, expected[k], rtol=1e-6, atol=1e-6)
    # a fresh EMA loaded at update 3 and fed the same weights ends bit for bit where the first did
    again = make_ema(torch.nn.Linear(4, 3), cfg)
    again.load_state_dict(saved)
    assert int(again.n_averaged) == 3
    probe = torch.nn.Linear(4, 3)
    for w in history[3:]:
        probe.load_state_dict(w)
        again.update_parameters(probe)
    for (k, a), b in zip(ema.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k
    assert not torch.equal(ema.module.weight.detach(), net.weight.detach())
