"""Equation and property tests of phaseplan.py (tiny preset, fixed seeds, CPU, seconds)."""

import copy
import math
import os
import sys
import types

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import phaseplan as pp  # noqa: E402

torch.set_num_threads(1)


def tiny(method="phaseplan", **kw):
    return pp.make_config("tiny", method=method, **kw)


def build(method="phaseplan", seed=0, **kw):
    torch.manual_seed(seed)
    return pp.PhasePlanModel(tiny(method, **kw))


def batch_for(cfg, B=3, seed=0):
    return pp.random_batch(cfg, B, torch.Generator().manual_seed(seed))


def randomize_(module, seed=123, std=0.3):
    """Give zero-initialised parameters (adaRMSNorm gates, f_M's last layer) random values,
    standing in for trained weights."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            if torch.all(p == 0):
                p.copy_(std * torch.randn(p.shape, generator=g))


def noise_for(cfg, B=3, seed=7):
    return torch.randn(B, cfg.H, cfg.d_a, generator=torch.Generator().manual_seed(seed))


def snapshot(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def changed(before, model, part):
    now = model.state_dict()
    keys = [k for k in before if k.split(".")[0] == part]
    assert keys, part
    return any(not torch.equal(before[k], now[k]) for k in keys)


# 1 ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["phaseplan", "phase_id", "unfrozen", "oracle", "histogram_film"])
def test_zero_init_modulation_equals_original(method):
    base = build("original", seed=0)
    randomize_(base.expert)  # a "pretrained" base: gates are non-zero
    model = build(method, seed=1)
    model.load_parts(base.state_dict(), pp.BASE_PARTS + pp.SPEED_PARTS)  # E, the expert, the speed
    batch, eps = batch_for(model.cfg), noise_for(model.cfg)
    assert torch.equal(base.sample_actions(batch, eps), model.sample_actions(batch, eps))
    randomize_(model.plan_cond.f_M[-1])  # the path is connected once f_M's last layer is not 0
    assert not torch.allclose(base.sample_actions(batch, eps), model.sample_actions(batch, eps))


# 2 ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["independent", "interactive"])
def test_planner_query_independence(mode):
    cfg = tiny(planner_queries=mode)
    torch.manual_seed(0)
    planner = pp.OrderedPlanner(cfg)
    X_t = torch.randn(2, 20, cfg.d_model)
    X_mask = torch.ones(2, 20, dtype=torch.bool)
    X_mask[1, -5:] = False
    Q0, logits0 = planner(X_t, X_mask)
    j = 5
    others = [h for h in range(cfg.H) if h != j]
    with torch.no_grad():
        planner.u[j] += 1.0
    Q1, logits1 = planner(X_t, X_mask)
    assert not torch.allclose(Q0[:, j], Q1[:, j])
    if mode == "independent":
        assert torch.equal(Q0[:, others], Q1[:, others])
        assert torch.equal(logits0[:, others], logits1[:, others])
    else:
        assert not torch.allclose(Q0[:, others], Q1[:, others])


def test_planner_state_language_ignores_images():
    """The "state_language" planner reads no image: E itself must not leak them into the state and
    language tokens the planner reads."""
    cfg = tiny(planner_inputs="state_language")
    model = build("phaseplan", planner_inputs="state_language")
    batch = batch_for(cfg)
    other = dict(batch, head=-batch["head"], wrist=batch["wrist"].flip(0))
    Q_a = model.planner(*model.encoder(batch))[0]  # other images through the whole encoder
    Q_b = model.planner(*model.encoder(other))[0]
    torch.testing.assert_close(Q_a, Q_b, rtol=0, atol=1e-6)
    full = build("phaseplan")
    assert not torch.allclose(full.planner(*full.encoder(batch))[0], full.planner(*full.encoder(other))[0])


def test_hand_proprio_reads_the_hand_closure_alone():
    """proprio "hand": E's output does not change with the joint entries of the state, and does with
    the hand closure (its last entry); the default reads the joints too."""
    batch = batch_for(tiny())
    joints = dict(batch, state=torch.cat([-batch["state"][:, :-1], batch["state"][:, -1:]], 1))
    hand = dict(batch, state=torch.cat([batch["state"][:, :-1], -batch["state"][:, -1:]], 1))
    model = build(proprio="hand")
    torch.testing.assert_close(model.encoder(batch)[0], model.encoder(joints)[0], rtol=0, atol=0)
    assert not torch.allclose(model.encoder(batch)[0], model.encoder(hand)[0])
    full = build()
    assert not torch.allclose(full.encoder(batch)[0], full.encoder(joints)[0])
    with pytest.raises(AssertionError):
        tiny(proprio="joints")


# 3 ------------------------------------------------------------------------------------------
def test_per_position_locality():
    cfg = tiny()
    torch.manual_seed(0)
    cond = pp.PlanConditioner(cfg)
    randomize_(cond.f_M[-1])
    B, H, D, K, j = 2, cfg.H, cfg.d_model, cfg.n_phases, 3
    others = [h for h in range(H) if h != j]
    Q, p = torch.randn(B, H, D), torch.randn(B, H, K).softmax(-1)
    Q2, p2 = Q.clone(), p.clone()
    Q2[:, j] += 1.0
    p2[:, j] = p[:, j].roll(1, -1)
    # Eq. (5): e_{t,h} depends on (Q_{t,h}, p_{t,h}) only
    e, e2 = cond.plan_feature(Q, p), cond.plan_feature(Q2, p2)
    assert torch.equal(e[:, others], e2[:, others]) and not torch.allclose(e[:, j], e2[:, j])
    # Eq. (6): gamma, beta of position h depend on e_{t,h} only
    gamma, beta = cond(Q, p)
    gamma2, beta2 = cond(Q2, p2)
    assert gamma.shape == (B, H, cfg.expert_layers, D)
    for a, b in ((gamma, gamma2), (beta, beta2)):
        assert torch.equal(a[:, others], b[:, others]) and not torch.allclose(a[:, j], b[:, j])
    # Eq. (7): perturbing e_j changes x~ only at j
    x = torch.randn(B, H, D)
    x_tilde = pp.modulate(x, gamma[:, :, 0], beta[:, :, 0])
    x_tilde2 = pp.modulate(x, gamma2[:, :, 0], beta2[:, :, 0])
    assert torch.equal(x_tilde[:, others], x_tilde2[:, others])
    assert not torch.allclose(x_tilde[:, j], x_tilde2[:, j])
    # the same inside the action expert's adaRMSNorm (time terms added)
    norm = pp.AdaRMSNorm(D)
    randomize_(norm)
    c = torch.randn(B, D)
    y, _ = norm(x, c, gamma[:, :, 0], beta[:, :, 0])
    y2, _ = norm(x, c, gamma2[:, :, 0], beta2[:, :, 0])
    assert torch.equal(y[:, others], y2[:, others]) and not torch.allclose(y[:, j], y2[:, j])
    # Eq. (7) itself: (1 + gamma) * RMSNorm(x) + beta
    rms = x / x.pow(2).mean(-1, keepdim=True).add(1e-6).sqrt()
    assert torch.allclose(x_tilde, (1 + gamma[:, :, 0]) * rms + beta[:, :, 0], atol=1e-6)


# 4 ------------------------------------------------------------------------------------------
def test_phase_loss_masks_invalid_positions():
    g = torch.Generator().manual_seed(0)
    B, H, K = 3, 6, 4
    logits = torch.randn(B, H, K, generator=g)
    z = torch.randint(0, K, (B, H), generator=g)
    valid = torch.ones(B, H, dtype=torch.bool)
    valid[0, 4:] = False
    valid[2, 1:] = False
    loss = pp.phase_loss(logits, z, valid)
    logits2, z2 = logits.clone(), z.clone()
    logits2[~valid] = 1e3 * torch.randn(int((~valid).sum()), K, generator=g)
    z2[~valid] = (z[~valid] + 1) % K
    assert torch.equal(loss, pp.phase_loss(logits2, z2, valid))
    z2[~valid] = -1  # a padding label is never read
    assert torch.equal(loss, pp.phase_loss(logits2, z2, valid))
    terms = [-torch.log_softmax(logits[b, h], -1)[z[b, h]] for b in range(B) for h in range(H) if valid[b, h]]
    assert torch.allclose(loss, torch.stack(terms).sum() / len(terms), atol=1e-6)


# 5 ------------------------------------------------------------------------------------------
def test_flow_matching_conventions():
    g = torch.Generator().manual_seed(0)
    A, eps = torch.randn(4, 16, 8, generator=g), torch.randn(4, 16, 8, generator=g)
    tau = torch.tensor([1.0, 0.0, 0.25, 0.7])
    x_tau, u_t = pp.flow_interpolate(A, eps, tau)
    assert torch.equal(x_tau[0], eps[0]) and torch.equal(x_tau[1], A[1])  # tau = 1 noise, tau = 0 data
    assert torch.allclose(x_tau[2], 0.25 * eps[2] + 0.75 * A[2])
    assert torch.allclose(x_tau[3], 0.7 * eps[3] + 0.3 * A[3])
    assert torch.equal(u_t, eps - A)
    taus = pp.sample_tau(20000, torch.Generator().manual_seed(1))
    assert taus.min() >= 0.001 and taus.max() <= 1.0
    assert abs(taus.mean().item() - (0.6 * 0.999 + 0.001)) < 0.01  # E[Beta(1.5, 1)] = 0.6
    valid = torch.ones(4, 16, dtype=torch.bool)
    valid[0, 8:] = False
    v = torch.randn(4, 16, 8, generator=g)
    ref = ((v - u_t) ** 2).mean(-1)[valid].mean()
    assert torch.allclose(pp.flow_loss(v, u_t, valid), ref)


def test_euler_sampler_point_mass_and_gaussian():
    c = torch.linspace(-1, 1, 8)
    seen = []

    def v_point(x, tau):  # exact velocity of A ≡ c: E[eps - A | x_tau] = (x - c) / tau
        seen.append(tau[0].item())
        return (x - c) / tau[:, None, None]

    eps = torch.randn(5, 16, 8, generator=torch.Generator().manual_seed(0))
    x = pp.euler_sample(v_point, eps, 10)
    assert torch.allclose(x, c.expand_as(x), atol=1e-5)
    assert len(seen) == 10 and torch.allclose(torch.tensor(seen), torch.linspace(1.0, 0.1, 10))

    m, s = 0.5, 0.3  # A ~ N(m, s^2), independent of eps

    def v_gauss(x, tau):  # E[eps - A | x_tau] in closed form
        t = tau[:, None, None]
        r = (x - (1 - t) * m) / (t**2 + (1 - t) ** 2 * s**2)
        return t * r - (m + (1 - t) * s**2 * r)

    eps = torch.randn(64, 16, 8, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    # the probability-flow ODE maps eps to m + s * eps; Euler keeps the mean exactly
    assert torch.allclose(pp.euler_sample(v_gauss, torch.zeros_like(eps), 10), torch.full_like(eps, m))
    assert torch.allclose(pp.euler_sample(v_gauss, eps, 1000), m + s * eps, atol=5e-3)


# 6 ------------------------------------------------------------------------------------------
def test_ours_p_bit_identical_to_original():
    batch = batch_for(tiny("original"))
    models, actions = {}, {}
    for method in ("original", "ours_p"):
        torch.manual_seed(0)
        models[method] = pp.PhasePlanModel(tiny(method))
        actions[method] = models[method].sample_actions(batch)  # noise from the global generator
    assert models["original"].part_state_dict().keys() == models["ours_p"].part_state_dict().keys()
    for k, v in models["original"].part_state_dict().items():
        assert torch.equal(v, models["ours_p"].part_state_dict()[k])
    assert torch.equal(actions["original"], actions["ours_p"])
    for method, model in models.items():  # stage-2 training, same seed
        torch.manual_seed(1)
        opt = torch.optim.Adam(model.set_stage(2), lr=1e-2)
        for step in range(3):
            opt.zero_grad()
            model.compute_loss(batch_for(model.cfg, seed=step), stage=2)["loss"].backward()
            opt.step()
        torch.manual_seed(2)
        actions[method] = model.sample_actions(batch)
    assert torch.equal(actions["original"], actions["ours_p"])


@pytest.mark.parametrize("method", [m.name for m in pp.METHOD_TABLE if m.train_plan_input])
def test_teacher_forcing_trains_on_the_true_plan_and_samples_from_the_planner(method):
    """Stage 2's loss is the oracle's (the true phases stand for p in Eq. 5); the chunks read the
    planner's plan as the method's plan_input says, never the labels."""
    oracle = build("oracle")
    randomize_(oracle)
    model, phaseplan = build(method), build("phaseplan")
    for m in (model, phaseplan):
        m.load_state_dict(oracle.state_dict())
    batch, eps, K = batch_for(model.cfg), noise_for(model.cfg), model.cfg.n_phases
    losses = []
    for m in (oracle, model, phaseplan):
        torch.manual_seed(5)  # the same tau and noise
        losses.append(m.compute_loss(batch, stage=2)["loss"])
    assert torch.equal(losses[0], losses[1]) and not torch.equal(losses[1], losses[2])
    A = model.sample_actions(batch, eps)
    assert torch.equal(A, model.sample_actions(dict(batch, phase=(batch["phase"] + 1) % K), eps))
    p = model.predict_phases(batch)
    plan = p if pp.METHODS[method].plan_input == "p" else torch.nn.functional.one_hot(p.argmax(-1), K).float()
    assert torch.equal(A, oracle.sample_actions(batch, eps, plan_p=plan))  # the oracle's expert on that plan


# 7 ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["original", "phaseplan", "histogram_film", "oracle"])
def test_cached_sampler_equals_naive(method):
    model = build(method)
    randomize_(model)
    batch, eps = batch_for(model.cfg), noise_for(model.cfg)
    cached = model.sample_actions(batch, eps, cached=True)
    naive = model.sample_actions(batch, eps, cached=False)
    assert torch.allclose(cached, naive, atol=1e-5)


@pytest.mark.parametrize("method", ["original", "phaseplan"])
def test_the_belt_speed_reaches_the_expert_alone_and_trains_in_stage_2(method):
    """Without a told speed the expert reads the estimator's, from the head views at t and t - history: a
    still belt (the same view twice) gives other actions; the plan does not read the speed; the cached
    sampler and the feature cache (speed_hat) agree with running the estimator; stage 2 trains the speed
    token and the per-position term, E and the estimator stay frozen."""
    model = build(method)
    randomize_(model)  # the per-position term starts at zero
    batch, eps = batch_for(model.cfg), noise_for(model.cfg)
    still = {**batch, "head_past": batch["head"]}
    A = model.sample_actions(batch, eps)
    assert not torch.allclose(A, model.sample_actions(still, eps), atol=1e-4)
    assert torch.allclose(A, model.sample_actions(batch, eps, cached=False), atol=1e-5)
    if model.planner is not None:
        assert torch.equal(model.predict_phases(batch), model.predict_phases(still))
    cache = {**model.frozen_features(batch, 2), **{k: batch[k] for k in ("actions", "phase", "valid")}}
    with torch.no_grad():
        raw, cached = (model.stage2_loss(b, torch.Generator().manual_seed(5))["flow"] for b in (batch, cache))
    assert torch.allclose(raw, cached, atol=1e-6)
    parts = model.trainable_parts(2)
    assert "speed_tok" in parts and "speed_x" in parts and "speed_est" not in parts
    before = snapshot(model)
    opt = torch.optim.Adam(model.set_stage(2), lr=1e-2)
    model.compute_loss({**batch, "speed": torch.full((3,), 0.05)}, 2)["loss"].backward()
    opt.step()
    assert changed(before, model, "speed_tok") and changed(before, model, "speed_x")
    assert not changed(before, model, "encoder") and not changed(before, model, "speed_est")


def test_a_told_speed_is_normalized_and_noised_only_while_training():
    """belt_speed: the batch's "speed" as (v - speed_mean) / speed_std; with gradients on, plus noise of
    standard deviation speed_noise drawn from the generator; without it, exactly the normalized speed; the
    estimator otherwise."""
    model = build("original")
    cfg, v = model.cfg, torch.full((20000,), 0.06)
    s = (0.06 - cfg.speed_mean) / cfg.speed_std
    with torch.no_grad():
        assert torch.allclose(model.belt_speed({"speed": v}), torch.full_like(v, s))
    noisy = model.belt_speed({"speed": v}, torch.Generator().manual_seed(0)) - s
    assert abs(float(noisy.mean())) < 0.02 and float(noisy.std()) == pytest.approx(cfg.speed_noise, rel=0.03)
    again = model.belt_speed({"speed": v}, torch.Generator().manual_seed(0)) - s
    assert torch.equal(noisy, again)
    batch = batch_for(cfg)
    with torch.no_grad():
        assert torch.equal(model.belt_speed(batch), model.speed_est(batch["head"], batch["head_past"]))


def test_the_speed_stage_fits_the_estimator_alone():
    """SPEED_STAGE: the squared error of s_hat against the normalized told speed; only speed_est trains."""
    model = build("phaseplan")
    batch = {**batch_for(model.cfg), "speed": torch.tensor([0.03, 0.05, 0.07])}
    s = (batch["speed"] - model.cfg.speed_mean) / model.cfg.speed_std
    with torch.no_grad():
        want = ((model.speed_est(batch["head"], batch["head_past"]) - s) ** 2).mean()
        assert torch.allclose(model.compute_loss(batch, pp.SPEED_STAGE)["loss"], want)
    before = snapshot(model)
    opt = torch.optim.Adam(model.set_stage(pp.SPEED_STAGE), lr=1e-2)
    model.compute_loss(batch, pp.SPEED_STAGE)["loss"].backward()
    opt.step()
    assert changed(before, model, "speed_est")
    assert not any(changed(before, model, p) for p in ("encoder", "expert", "speed_tok", "planner"))


def test_noise_scale_scales_the_starting_noise_and_zero_is_the_flow_from_zeros():
    model = build("phaseplan")
    randomize_(model)
    batch, eps = batch_for(model.cfg), noise_for(model.cfg)
    assert torch.equal(model.sample_actions(batch, eps, noise_scale=1.0), model.sample_actions(batch, eps))
    half = model.sample_actions(batch, eps, noise_scale=0.5)
    assert torch.equal(half, model.sample_actions(batch, 0.5 * eps))
    assert not torch.allclose(half, model.sample_actions(batch, eps), atol=1e-3)
    zero = model.sample_actions(batch, eps, noise_scale=0.0)
    assert torch.equal(zero, model.sample_actions(batch, torch.zeros_like(eps)))  # whatever the noise
    assert torch.equal(zero, model.sample_actions(batch, 1 - 3 * eps, noise_scale=0.0))


# 8 ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["phaseplan", "unfrozen", "histogram", "histogram_film"])
def test_stage_parameter_selection(method):
    model = build(method)
    randomize_(model.expert)
    for stage in (1, 2) if model.trainable_parts(1) else (2,):
        params = model.set_stage(stage)
        assert {id(p) for p in params} == {id(p) for p in model.parameters() if p.requires_grad}
        before = snapshot(model)
        opt = torch.optim.Adam(params, lr=1e-2)
        for step in range(3):
            opt.zero_grad()
            model.compute_loss(batch_for(model.cfg, seed=step), stage)["loss"].backward()
            opt.step()
        trained = model.trainable_parts(stage)
        assert not changed(before, model, "encoder")  # E is always frozen
        for part in ("expert", "planner", "hist_planner", "plan_cond", "hist_aux"):
            if getattr(model, part) is not None:
                assert changed(before, model, part) == (part in trained), (stage, part)
    if pp.METHODS[method].trains_planner_in_stage2:  # L_flow itself reaches the planner
        randomize_(model.plan_cond.f_M[-1])
        model.zero_grad()
        model.compute_loss(batch_for(model.cfg), 2)["flow"].backward()
        assert model.planner.u.grad is not None and model.planner.u.grad.abs().sum() > 0
    assert (
        model.trainable_parts(2)
        == {
            "phaseplan": ("expert", "speed_tok", "speed_x", "plan_cond"),
            "unfrozen": ("expert", "speed_tok", "speed_x", "plan_cond", "planner"),
            "histogram": ("expert", "speed_tok", "speed_x", "hist_aux"),
            "histogram_film": ("expert", "speed_tok", "speed_x", "plan_cond"),
        }[method]
    )


# 9 ------------------------------------------------------------------------------------------
def test_shapes_of_every_method():
    cfg0 = tiny("original")
    B, base_keys = 3, None
    batch = batch_for(cfg0, B)
    for method in pp.METHODS:
        model = build(method)
        cfg = model.cfg
        keys = set(model.part_state_dict())
        assert base_keys is None or keys == base_keys  # E + expert names shared
        base_keys = keys
        X_t, X_mask = model.encoder(batch)
        N = pp.n_image_tokens(cfg) + 1 + cfg.max_tokens
        assert X_t.shape == (B, N, cfg.d_model) and X_mask.shape == (B, N)
        for stage in (0, 1, 2):
            if stage == 1 and not model.trainable_parts(1):
                continue
            losses = model.compute_loss(batch, stage)
            assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values()), (method, stage)
        m = pp.METHODS[method]
        assert set(model.compute_loss(batch, 2)) == {"loss", "flow"} | (
            {"hist"} if m.aux_loss == "histogram_kl" else {"phase"} if m.aux_loss == "phase" else set()
        )
        noise = torch.randn(B, cfg.H, cfg.d_a, generator=torch.Generator().manual_seed(1))
        A = model.sample_actions(batch, noise=noise)
        assert A.shape == (B, cfg.H, cfg.d_a)
        gamma, beta = model.plan_modulation(batch, X_t, X_mask)
        if m.conditions is not None:
            n = 1 if m.conditions == "global" else cfg.H  # one global modulation / per position
            assert gamma.shape == beta.shape == (B, n, cfg.expert_layers, cfg.d_model)
        else:
            assert gamma is None and beta is None
        # the actions and the plan from one pass of E: the same as sampling and predicting apart
        A_1, p_1 = model.sample_actions(batch, noise=noise, with_plan=True)
        assert torch.equal(A_1, A)
        if model.planner is not None or model.hist_planner is not None:
            p = model.predict_phases(batch)
            assert p.shape == (B, cfg.H if model.planner is not None else 1, cfg.n_phases)
            assert torch.equal(p_1, p)
        else:
            assert p_1 is None
    y = pp.phase_histogram(batch["phase"], batch["valid"], cfg0.n_phases)
    assert y.shape == (B, cfg0.n_phases) and torch.allclose(y.sum(-1), torch.ones(B))
    z, valid = batch["phase"][0], batch["valid"][0]
    assert torch.allclose(y[0], torch.bincount(z[valid], minlength=cfg0.n_phases) / valid.sum())


def test_tokenize():
    ids, mask = pp.tokenize(["Pick the RED package, quickly!", "basket"], max_len=6)
    assert ids.shape == mask.shape == (2, 6) and ids.dtype == torch.long and mask.dtype == torch.bool
    v = {w: i for i, w in enumerate(pp.VOCAB)}
    assert ids[0].tolist() == [v["pick"], v["the"], v["red"], v["package"], v["<unk>"], v["<pad>"]]
    assert mask.sum(1).tolist() == [5, 1]
    one, _ = pp.tokenize("pick", max_len=4)
    assert one.shape == (1, 4)


def test_compute_loss_is_the_stage_loss():
    """compute_loss(batch, stage) is pretrain_loss / stage1_loss / stage2_loss, the same draws from the
    same generator; there is no other stage."""
    batch = batch_for(tiny())
    for method in ("phaseplan", "histogram", "histogram_film"):
        model = build(method)
        randomize_(model)
        stages = {0: model.pretrain_loss, 1: model.stage1_loss, 2: model.stage2_loss}
        for stage, loss_of in stages.items():
            if stage == 1 and not model.trainable_parts(1):
                with pytest.raises(ValueError):
                    model.stage1_loss(batch)
                continue
            a = model.compute_loss(batch, stage, torch.Generator().manual_seed(4))
            b = loss_of(batch, torch.Generator().manual_seed(4))
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), (method, stage)
        with pytest.raises(KeyError):
            model.compute_loss(batch, 3)


def test_load_parts_requires_every_base_key():
    model = build("phaseplan")
    state = copy.deepcopy(build("original", seed=3).state_dict())
    state.pop(next(k for k in state if k.startswith("expert.")))
    with pytest.raises(KeyError):
        model.load_parts(state)


# 10 -----------------------------------------------------------------------------------------
def test_kl_loss_against_a_hand_computed_value():
    y = torch.tensor([[0.5, 0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    p_hat = torch.tensor([[0.25, 0.25, 0.25, 0.25], [0.5, 0.25, 0.125, 0.125]])
    # row 1: 2 * 0.5 * ln(0.5 / 0.25) = ln 2; row 2: 1 * ln(1 / 0.5) = ln 2 (0 log 0 = 0); mean ln 2
    assert pp.kl_loss(y, p_hat.log()).item() == pytest.approx(0.693147, abs=1e-6)
    assert pp.kl_loss(p_hat, p_hat.log()).item() == pytest.approx(0.0, abs=1e-7)


TOY_H = 8


def toy_batch(cfg, B, g):
    """A toy task whose actions depend only on the phase: the window stays in WAIT until a boundary
    position b (0..H), then switches to phase k; every action dimension at position h is a level of
    z_h alone. The state tells b and k; the images and words carry nothing."""
    b = torch.randint(0, TOY_H + 1, (B,), generator=g)  # (B,)
    k = torch.randint(1, cfg.n_phases, (B, 1), generator=g)  # (B, 1)
    z = (torch.arange(TOY_H)[None] >= b[:, None]).long() * k  # (B, H)
    levels = torch.tensor([-0.8, 0.8, -0.3, 0.3])
    state = torch.stack([b.float() / TOY_H * 2 - 1, k[:, 0].float() - 2], 1)  # (B, 2)
    tokens, mask = pp.tokenize(["pick"] * B, cfg.vocab, cfg.max_tokens)
    S = cfg.image_size
    return {
        "head": torch.zeros(B, 3, S, S),
        "head_past": torch.zeros(B, 3, S, S),
        "wrist": torch.zeros(B, 3, S, S),
        "state": state,
        "tokens": tokens,
        "token_mask": mask,
        "actions": levels[z][..., None].expand(B, TOY_H, cfg.d_a).clone(),
        "phase": z,
        "valid": torch.ones(B, TOY_H, dtype=torch.bool),
    }


def fit(model, stage, steps, seed=0):
    opt = torch.optim.Adam(model.set_stage(stage), lr=3e-3)
    data, noise = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed + 1)
    for _ in range(steps):
        loss = model.compute_loss(toy_batch(model.cfg, 32, data), stage, noise)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_the_plan_path_learns_what_the_actions_need():
    """Stage 1 then stage 2 on the toy task, every method from the same frozen (random) E and the
    same steps: the ordered plan hands the expert each position's phase, so PhasePlan and the
    oracle reach a far lower action error than Original in the same budget."""
    cfg = lambda m: tiny(m, H=TOY_H, image_size=16, d_s=2, d_a=2)  # noqa: E731
    torch.manual_seed(0)
    stage1 = pp.PhasePlanModel(cfg("phaseplan"))
    fit(stage1, 1, 150)
    test = toy_batch(stage1.cfg, 512, torch.Generator().manual_seed(99))
    assert (stage1.predict_phases(test).argmax(-1) == test["phase"]).float().mean() > 0.95
    eps = torch.randn(test["actions"].shape, generator=torch.Generator().manual_seed(5))
    mae = {}
    for method in ("original", "phaseplan", "oracle"):
        torch.manual_seed(0)
        model = pp.PhasePlanModel(cfg(method))
        model.load_parts(stage1.state_dict(), pp.BASE_PARTS + (("planner",) if model.planner is not None else ()))
        fit(model, 2, 100)
        mae[method] = (model.sample_actions(test, noise=eps) - test["actions"]).abs().mean().item()
    assert mae["phaseplan"] < 0.5 * mae["original"] and mae["oracle"] < 0.5 * mae["original"], mae


def test_inverse_frequency_weights_have_mean_one_and_raise_a_rare_phase():
    counts = torch.tensor([600, 300, 100, 0])  # WAIT, ACT, RELEASE (rare), RETURN_HOME absent
    w = pp.inverse_frequency_weights(counts)
    f = counts / counts.sum()
    assert float((f * w).sum()) == pytest.approx(1.0) and w[3] == 0 and w[2] > w[1] > w[0]
    # positions labelled in exactly these proportions, every position's squared error 1
    z = torch.repeat_interleave(torch.arange(4), counts).reshape(50, 20)  # (B, H)
    valid = torch.ones_like(z, dtype=torch.bool)
    u_t = torch.zeros(50, 20, 8)
    weights = w[z]
    assert float(pp.flow_loss(torch.ones_like(u_t), u_t, valid, weights)) == pytest.approx(1.0)  # the scale stays
    rare = (z == 2)[..., None].float()  # error only on the rare positions
    share = float(pp.flow_loss(rare, u_t, valid, weights)) / float(
        pp.flow_loss(torch.ones_like(u_t), u_t, valid, weights)
    )
    assert share > float(pp.flow_loss(rare, u_t, valid)) == pytest.approx(0.1)  # unweighted: its 10%
    assert share == pytest.approx(1 / 3)  # each present phase now carries an equal share


def test_phase_position_counts_match_counting_the_windows():
    import data

    labels = [np.array([0, 0, 1, 1, 2, 3, 3]), np.array([1, 2, 2])]
    demos = types.SimpleNamespace(labels=labels, episodes=[None, None])
    H, counts = 3, np.zeros(4, np.int64)
    for i, t, _, _ in data.window_index(demos, [0, 1], H):  # every window, its valid positions
        for z in labels[i][t : t + H]:
            counts[z] += 1
    assert data.phase_position_counts(demos, [0, 1], H, 4).tolist() == counts.tolist()


# ---- Box-level supervision (Sec. 4.3): the attention share and its loss --------------------


def test_box_attention_share_on_a_hand_made_map():
    """4 head-image tokens, then 4 wrist tokens and 2 others; the box covers head tokens 1 and 2.
    Query 0: head mass 0.1 + 0.2 + 0.05 + 0.05 = 0.4, of it 0.25 inside -> 0.625; query 1: equal
    head mass -> 0.5. Wrist and other tokens never count, whatever their mass."""
    alpha = torch.tensor([[[0.1, 0.2, 0.05, 0.05, 0.3, 0.1, 0.1, 0.0, 0.1, 0.0], [0.01] * 4 + [0.16] * 6]])
    box = torch.tensor([[False, True, True, False]])
    share = pp.box_attention_share(alpha, box)  # (1, 2)
    assert share[0].tolist() == pytest.approx([0.625, 0.5])
    expected = -(math.log(0.625) + math.log(0.5)) / 2
    no_box = torch.zeros(1, 4, dtype=torch.bool)  # a frame without any box is left out of the loss
    both = pp.box_loss(torch.cat([alpha, alpha]), torch.cat([box, no_box]))
    assert both.item() == pytest.approx(expected)
    assert pp.box_loss(alpha, no_box).item() == 0.0


def test_box_loss_pulls_attention_into_the_box():
    scores = torch.zeros(1, 1, 10, requires_grad=True)  # uniform attention
    box = torch.tensor([[True, False, False, False]])
    before = pp.box_attention_share(scores.softmax(-1), box).item()
    pp.box_loss(scores.softmax(-1), box).backward()
    with torch.no_grad():
        after = pp.box_attention_share((scores - scores.grad).softmax(-1), box).item()
    assert before == pytest.approx(0.25) and after > before


def test_planner_attention_is_a_distribution_over_the_unmasked_tokens_and_changes_nothing():
    cfg = pp.make_config("tiny", method="phaseplan")
    model = pp.PhasePlanModel(cfg).eval()
    batch = pp.random_batch(cfg, batch_size=3, generator=torch.Generator().manual_seed(0))
    X_t, X_mask = model.encoder(batch)
    Q, logits, alpha = model.planner(X_t, X_mask, attention=True)
    assert alpha.shape == (3, cfg.H, X_t.shape[1])
    assert torch.allclose(alpha.sum(-1), torch.ones(3, cfg.H), atol=1e-5)
    assert (alpha[~X_mask[:, None, :].expand_as(alpha)] == 0).all()
    Q2, logits2 = model.planner(X_t, X_mask)
    assert torch.equal(Q, Q2) and torch.equal(logits, logits2)
