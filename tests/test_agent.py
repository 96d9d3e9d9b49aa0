"""The learning core: GAE, the rollouts' autoreset handling, training, checkpoints, policies."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import sim
from agent.a2c import A2C
from agent.agent_sims import (
    AGENT_SIMS,
    C172_A2C_SETTINGS,
    C172_OBSERVATION_BOUNDS,
    C172_ON_POLICY_SETTINGS,
    C172_PROGRESS_ALTITUDE_FT,
    C172_PROGRESS_CAP,
    C172_PROGRESS_HEADING_DEG,
    c172_progress,
    c172_seed_task_shaping,
)
from agent.networks import ActorCritic, NetworkConfig
from agent.normalization import ReturnScaler, RunningNormalizer
from agent.onpolicy import OnPolicyConfig, Rollout, gae, smoothness_penalty
from agent.policy import load_policy
from agent.trainer import Trainer, make_config, merge_settings
from sim.c172 import OBSERVATION_INDEX
from sim.flight import fly_batch

SHORT = {"episode_s": 6.0}


def short_envs(num_envs: int, **task) -> gym.vector.VectorEnv:
    return gym.make_vec(sim.C172_ENV_ID, num_envs, vectorization_mode="sync", **{**SHORT, **task})


def test_gae_bootstraps_truncation_but_not_termination():
    gamma, lam = 0.9, 0.8
    rewards = np.array([[1.0, 1.0], [2.0, 2.0]])
    values = np.array([[0.5, 0.5], [0.25, 0.25]])
    next_values = np.array([[0.25, 0.25], [4.0, 4.0]])  # V of what each step returned
    terminated = np.array([[0.0, 0.0], [1.0, 0.0]])  # env 0 terminates, env 1 truncates
    dones = np.array([[0.0, 0.0], [1.0, 1.0]])
    advantages = gae(rewards, values, next_values, terminated, dones, gamma, lam)
    last = np.array([2.0 - 0.25, 2.0 + gamma * 4.0 - 0.25])
    first = 1.0 + gamma * 0.25 - 0.5 + gamma * lam * last
    np.testing.assert_allclose(advantages, [first, last])


def test_gae_does_not_leak_across_episodes():
    # Step 0 ends an episode: what happens after it must not change its advantage.
    kwargs = {
        "values": np.zeros((2, 1)),
        "next_values": np.zeros((2, 1)),
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "terminated": np.array([[0.0], [0.0]]),
        "dones": np.array([[1.0], [0.0]]),
    }
    a = gae(rewards=np.array([[1.0], [0.0]]), **kwargs)
    b = gae(rewards=np.array([[1.0], [100.0]]), **kwargs)
    assert a[0, 0] == b[0, 0] == 1.0


def test_rollouts_mask_the_reset_steps_of_next_step_autoreset():
    envs = short_envs(2, episode_s=0.5)  # 5 steps an episode
    trainer = Trainer(envs, "a2c", make_config("a2c", num_envs=2, n_steps=12), seed=0)
    trainer.train(total_steps=24)
    rollout, stats = trainer._collector.collect()
    # Episodes of 5 steps: every 6th step is a reset step, masked out.
    assert rollout.valid.sum().item() == 2 * 12 - 2 * 2
    assert stats.lengths
    assert set(stats.lengths) == {5}
    envs.close()


def test_normalizer_bounds_then_normalises_and_round_trips():
    normalizer = RunningNormalizer((2,), bounds=[(-1.0, 1.0), (-np.inf, np.inf)])
    out = normalizer(np.array([[5.0, 10.0], [-5.0, 20.0]]))
    assert out.shape == (2, 2)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(normalizer.mean, [0.0, 15.0], atol=1e-6)  # 5 and -5 clipped to ±1
    copy = RunningNormalizer.from_tensors(normalizer.state_tensors())
    copy.training = normalizer.training = False
    probe = np.array([[0.3, 12.0]])
    np.testing.assert_array_equal(copy(probe), normalizer(probe))
    with pytest.raises(ValueError, match="low <= high"):
        RunningNormalizer((1,), bounds=[(1.0, 0.0)])
    speed = RunningNormalizer((2,), bounds=[(-np.inf, np.inf), (0.0, 0.0)], magnitudes=[(0, 1)])
    speed.training = False
    speed.mean[:] = 0.0
    speed.var[:] = 1.0
    np.testing.assert_allclose(speed(np.array([[3.0, -4.0]])), [[5.0, 0.0]], rtol=1e-6)
    assert RunningNormalizer.from_tensors(speed.state_tensors()).magnitudes.tolist() == [[0, 1]]
    pinned = RunningNormalizer((1,), bounds=[(0.0, 0.0)])
    for value in (-3.0, 5.0, 1e6):
        assert pinned(np.array([[value]])).tolist() == [[0.0]]  # an ignored input


def test_progress_shaping_rewards_closing_up_to_a_standard_rate_and_ignores_target_changes():
    before = np.zeros((4, 11), dtype=np.float32)
    after = np.zeros((4, 11), dtype=np.float32)
    before[:, 9] = 100.0
    after[:, 9] = [99.5, 92.0, 108.0, 99.5]  # closing slowly, closing fast, moving away
    before[0, 10], after[0, 10] = -20.0, -19.9
    changed = np.array([False, False, False, True])
    reward = c172_progress(before, after, {"target_changed": changed})
    slow = 0.5 / C172_PROGRESS_ALTITUDE_FT + 0.1 / C172_PROGRESS_HEADING_DEG
    np.testing.assert_allclose(
        reward, [slow, C172_PROGRESS_CAP, -8.0 / C172_PROGRESS_ALTITUDE_FT, 0.0], rtol=1e-4
    )


def evaluate_return(policy, seeds: list[int]) -> float:
    envs = short_envs(len(seeds), task="hold", episode_s=10.0)
    obs, _ = envs.reset(seed=seeds)
    total, done = np.zeros(len(seeds)), np.zeros(len(seeds), dtype=bool)
    while not done.all():
        obs, reward, terminated, truncated, _ = envs.step(policy.act(obs))
        total += np.where(done, 0.0, reward)
        done |= terminated | truncated
    envs.close()
    return float(total.mean())


@pytest.mark.parametrize("algo", ["a2c", "ppo"])
def test_short_training_measurably_improves_the_return(tmp_path, algo):
    torch.set_num_threads(1)
    envs = short_envs(8, task="hold", episode_s=10.0)
    settings = {"num_envs": 8, "n_steps": 16}
    if algo == "ppo":
        settings.update(n_steps=32, minibatch_size=128, epochs=4)
    trainer = Trainer(envs, algo, make_config(algo, **settings), 3, C172_OBSERVATION_BOUNDS)
    seeds = list(range(100, 108))
    trainer.train(total_steps=256)  # a first update gives the normaliser its statistics
    before = evaluate_return(load_policy(trainer.save_policy(tmp_path / "before.pt")), seeds)
    trainer.train(total_steps=30_000)
    after = evaluate_return(load_policy(trainer.save_policy(tmp_path / "after.pt")), seeds)
    envs.close()
    assert after > before + 5.0, (before, after)


@pytest.mark.timeout(600)  # 130-190 s here: the suite's 180 s is for tests that should be fast
@pytest.mark.parametrize("seed", [0, 1])
def test_a2c_learns_the_seed_tasks_heading_hold_on_every_seed_tried(tmp_path, seed):
    # A loose version of bench/seed_sweep.py's criterion, inside the suite's time: the C172's
    # A2C, 400 k steps on the seed task (about 130-190 s). Its policy averages the weights of the
    # last 64 k steps or so, so it lags the weights themselves: at 300 k, seed 1's was 11-24 deg
    # off. Heading comes first (docs/agent.md, "A2C on every seed"); after one update the policy
    # ends these episodes 52-106 deg off heading.
    torch.set_num_threads(1)
    agent_sim = AGENT_SIMS["c172"]
    envs = gym.make_vec(sim.C172_ENV_ID, 16, vectorization_mode="sync", task="hold-short")
    trainer = Trainer(
        envs,
        "a2c",
        make_config("a2c", **C172_A2C_SETTINGS),
        seed=seed,
        observation_bounds=agent_sim.observation_bounds,
        shaping=c172_seed_task_shaping,
        magnitudes=agent_sim.magnitudes,
    )
    trainer.train(total_steps=400_000)
    envs.close()
    policy = load_policy(trainer.save_policy(tmp_path / "a2c.pt"))
    flights = [gym.make(sim.C172_ENV_ID, task="hold-short") for _ in range(8)]
    logs = fly_batch(flights, policy, list(range(100, 108)), agent_hz=10.0)
    heading = OBSERVATION_INDEX["heading_error"]
    last_20_s = [np.abs(np.asarray(log.observations)[-200:, heading]).mean() for log in logs]
    assert not any(log.terminated for log in logs)
    assert np.mean(last_20_s) <= 10.0, last_20_s


@pytest.mark.parametrize(
    ("algo", "settings"),
    [
        # The C172's settings (docs/agent.md, "A2C on every seed"): the return scaler's
        # statistics travel with the checkpoint and the annealed learning rate resumes with it.
        ("ppo", {**C172_ON_POLICY_SETTINGS, "minibatch_size": 16, "epochs": 2}),
        ("a2c", C172_A2C_SETTINGS),
    ],
)
def test_checkpoints_restore_every_state_bit_for_bit_and_resume_deterministically(
    tmp_path, algo, settings
):
    envs = short_envs(2)
    config = make_config(algo, num_envs=2, n_steps=16, **settings)
    trainer = Trainer(envs, algo, config, seed=7, observation_bounds=C172_OBSERVATION_BOUNDS)
    trainer.train(total_steps=64)
    path = trainer.save_checkpoint(tmp_path / "checkpoint.pt")
    restored = Trainer.from_checkpoint(path, envs)
    assert (restored.global_step, restored.updates) == (64, 2)
    assert restored.history == trainer.history
    for a, b in zip(
        trainer.model.state_dict().values(), restored.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    moments = trainer.algorithm.optimizer.state_dict()["state"]
    for key, state in restored.algorithm.optimizer.state_dict()["state"].items():
        assert torch.equal(state["exp_avg"], moments[key]["exp_avg"])
        assert torch.equal(state["exp_avg_sq"], moments[key]["exp_avg_sq"])
    np.testing.assert_array_equal(restored.normalizer.mean, trainer.normalizer.mean)
    np.testing.assert_array_equal(restored.normalizer.var, trainer.normalizer.var)
    np.testing.assert_array_equal(restored.normalizer.low, trainer.normalizer.low)
    if config.scale_returns:
        scaled, restored_scaled = (
            trainer.return_scaler.statistics,
            restored.return_scaler.statistics,
        )
        assert scaled.count > 64  # one update of the statistics per env step
        np.testing.assert_array_equal(restored_scaled.var, scaled.var)
        assert restored_scaled.count == scaled.count
    if config.actor_ema_decay > 0.0:
        averages = trainer.averaged_actor.state_dict(), restored.averaged_actor.state_dict()
        assert int(averages[1]["n_averaged"]) == 2
        for a, b in zip(*(average.values() for average in averages), strict=True):
            assert torch.equal(a, b)

    def resume_and_train() -> list[torch.Tensor]:
        resumed = Trainer.from_checkpoint(path, envs)
        resumed.train(total_steps=128)
        assert resumed.global_step == 128
        assert resumed.updates == 4
        delivered = resumed.policy_actor.parameters()
        return [p.detach().clone() for p in (*resumed.model.parameters(), *delivered)]

    first, second = resume_and_train(), resume_and_train()
    assert all(torch.equal(a, b) for a, b in zip(first, second, strict=True))
    assert not all(
        torch.equal(a, b) for a, b in zip(first, restored.model.parameters(), strict=True)
    )
    envs.close()


def test_the_delivered_policy_averages_the_actors_weights_and_leaves_training_unchanged(
    tmp_path,
):
    decay, updates = 0.9, 5

    def trained(actor_ema_decay: float) -> tuple[Trainer, list[list[torch.Tensor]]]:
        envs = short_envs(2)
        config = make_config("a2c", num_envs=2, n_steps=16, actor_ema_decay=actor_ema_decay)
        trainer, weights = Trainer(envs, "a2c", config), []
        trainer.train(
            config.batch_size * updates,
            lambda _: weights.append(
                [p.detach().clone() for p in trainer.model.actor.parameters()]
            ),
        )
        envs.close()
        return trainer, weights

    (plain, weights), (averaging, _) = trained(0.0), trained(decay)
    for a, b in zip(plain.model.parameters(), averaging.model.parameters(), strict=True):
        assert torch.equal(a, b)  # the average is a side copy: every training bit is the same
    expected = weights[0]  # the first update's weights, then one step of the average per update
    for step in weights[1:]:
        expected = [decay * e + (1.0 - decay) * w for e, w in zip(expected, step, strict=True)]
    delivered = load_policy(averaging.save_policy(tmp_path / "averaged.pt")).actor
    for e, d, w in zip(expected, delivered.parameters(), weights[-1], strict=True):
        torch.testing.assert_close(d, e)
        assert not torch.equal(d, w)
    current = load_policy(plain.save_policy(tmp_path / "plain.pt")).actor
    for c, w in zip(current.parameters(), weights[-1], strict=True):
        assert torch.equal(c, w)


def test_the_rate_falls_by_its_factor_once_the_criterion_is_met_and_a_checkpoint_keeps_it(
    tmp_path,
):
    envs = short_envs(2)
    config = make_config("a2c", num_envs=2, n_steps=16, criterion_lr_factor=0.1)
    trainer = Trainer(envs, "a2c", config)
    rates: list[float] = []

    def on_update(record: dict) -> None:
        rates.append(trainer.algorithm.optimizer.param_groups[0]["lr"])
        if record["update"] == 2:
            trainer.criterion_met()
            trainer.criterion_met()  # only the first call counts

    trainer.train(32 * 4, on_update)
    assert rates == pytest.approx([7e-4, 7e-4, 7e-5, 7e-5])
    assert trainer.criterion_step == 64
    restored = Trainer.from_checkpoint(trainer.save_checkpoint(tmp_path / "c.pt"), envs)
    assert restored.criterion_step == 64
    assert restored.learning_rate(total_steps=1000) == pytest.approx(7e-5)
    envs.close()


@pytest.mark.parametrize("factor", [0.0, 1.5, float("nan")])
def test_a_bad_criterion_rate_factor_is_refused(factor):
    with pytest.raises(ValueError, match="criterion_lr_factor"):
        make_config("a2c", criterion_lr_factor=factor)


@pytest.mark.parametrize("decay", [1.0, -0.1, float("nan"), float("inf")])
def test_a_bad_averaging_decay_is_refused(decay):
    with pytest.raises(ValueError, match="actor_ema_decay"):
        make_config("a2c", actor_ema_decay=decay)


def test_settings_overrides_merge_nested_settings_key_by_key():
    overrides = {"network": {"hidden": [32, 32]}, "learning_rate": 3e-4}
    config = make_config("a2c", **merge_settings(C172_A2C_SETTINGS, overrides))
    assert config.network.hidden == (32, 32)
    assert not config.network.state_dependent_std  # the C172's, kept under the override
    assert (config.learning_rate, config.clip_each_network) == (3e-4, True)
    assert C172_A2C_SETTINGS["network"] == {"state_dependent_std": False}  # not modified


def test_the_return_scaler_divides_by_the_running_std_of_the_discounted_return():
    scaler = ReturnScaler(num_envs=2, gamma=0.5)
    rewards = np.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])
    dones = np.array([[False, True], [False, False], [False, False]])
    # Discounted returns: env 0 runs on (1, 1.5, 1.75); env 1 ends after its first step (2, 2, 3).
    returns = np.array([[1.0, 2.0], [1.5, 2.0], [1.75, 3.0]])
    for t in range(3):
        scaled = scaler(rewards[t], dones[t])
        seen = returns[: t + 1].reshape(-1)
        np.testing.assert_allclose(scaled, rewards[t] / np.sqrt(seen.var() + 1e-8), rtol=1e-6)


def clipped_actor_gradient(clip_each_network: bool, target_scale: float) -> float:
    """The norm of the actor's gradient that one A2C update hands to Adam, with the critic's
    targets scaled by ``target_scale``."""
    torch.manual_seed(0)
    model = ActorCritic(3, 2, NetworkConfig(hidden=(8,)))
    generator = torch.Generator().manual_seed(1)
    t, n = 4, 8
    rollout = Rollout(
        obs=torch.randn(t, n, 3, generator=generator),
        next_obs=torch.randn(t, n, 3, generator=generator),
        actions=torch.randn(t, n, 2, generator=generator),
        log_probs=torch.zeros(t, n),
        values=torch.zeros(t, n),
        advantages=torch.randn(t, n, generator=generator),
        returns=target_scale * torch.randn(t, n, generator=generator),
        valid=torch.ones(t, n, dtype=torch.bool),
    )
    config = make_config("a2c", num_envs=n, n_steps=t, clip_each_network=clip_each_network)
    losses = A2C(model, config).update(rollout)
    assert losses["critic_grad_norm"] > config.max_grad_norm  # the critic's clip is active
    return torch.nn.utils.get_total_norm([p.grad for p in model.actor.parameters()]).item()


def test_clipping_each_network_apart_keeps_the_critics_error_out_of_the_actors_step():
    # One joint clip: the larger the critic's error, the smaller the actor's clipped gradient.
    assert clipped_actor_gradient(False, 100.0) < 0.2 * clipped_actor_gradient(False, 10.0)
    # Apart: the actor's gradient does not depend on the critic's targets at all.
    apart = clipped_actor_gradient(True, 100.0)
    assert apart == clipped_actor_gradient(True, 10.0)
    assert apart <= make_config("a2c").max_grad_norm + 1e-6


def test_a_state_independent_std_is_one_parameter_per_action_and_survives_a_policy_file(
    tmp_path,
):
    envs = short_envs(2)
    network = {"state_dependent_std": False, "init_std": 0.4}
    trainer = Trainer(envs, "a2c", make_config("a2c", num_envs=2, network=network), seed=0)
    assert trainer.model.actor.std is None
    obs = torch.randn(5, 11)
    np.testing.assert_allclose(trainer.model.actor(obs).stddev.detach(), 0.4, rtol=1e-6)
    trainer.train(total_steps=64)
    distribution = trainer.model.actor(obs)
    assert torch.equal(distribution.stddev[0], distribution.stddev[4])  # the same in every state
    assert not torch.allclose(distribution.stddev, torch.tensor(0.4))  # and learned
    policy = load_policy(trainer.save_policy(tmp_path / "policy.pt"))
    raw, _ = envs.reset(seed=3)
    trainer.normalizer.training = False  # as the policy file's: normalise without updating
    expected = trainer.model.actor(torch.from_numpy(trainer.normalizer(raw))).mean
    np.testing.assert_allclose(policy.act(raw), expected.clamp(-1, 1).detach().numpy(), atol=1e-6)
    envs.close()


def test_policy_files_act_on_one_observation_or_a_batch_and_reject_other_files(tmp_path):
    envs = short_envs(2)
    trainer = Trainer(envs, "a2c", make_config("a2c", num_envs=2), seed=0)
    trainer.train(total_steps=32)
    policy = load_policy(trainer.save_policy(tmp_path / "policy.pt", name="test"))
    obs, _ = envs.reset(seed=0)
    batch = policy.act(obs)
    assert batch.shape == (2, 4)
    assert (np.abs(batch) <= 1.0).all()
    np.testing.assert_allclose(policy.act(obs[0]), batch[0], atol=1e-6)
    assert policy.name == "test"
    assert policy.metadata["algo"] == "a2c"
    drawn = torch.get_rng_state()
    load_policy(tmp_path / "policy.pt")
    assert torch.equal(torch.get_rng_state(), drawn)  # a criterion check leaves training be
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable"):
        load_policy(tmp_path / "junk.pt")
    trainer.save_checkpoint(tmp_path / "checkpoint.pt")
    with pytest.raises(ValueError, match="expected a skybridge-gaussian-policy"):
        load_policy(tmp_path / "checkpoint.pt")
    with pytest.raises(ValueError, match="no such file"):
        load_policy(tmp_path / "missing.pt")
    with torch.no_grad():
        trainer.model.actor.mean.weight[0, 0] = float("nan")
    with pytest.raises(ValueError, match="weights are not all finite"):
        load_policy(trainer.save_policy(tmp_path / "diverged.pt"))
    envs.close()


def test_config_rejects_unknown_settings_and_documents_the_horizon():
    with pytest.raises(ValueError, match="unknown ppo settings"):
        make_config("ppo", learning_rat=1e-3)
    with pytest.raises(ValueError, match="unknown algorithm"):
        make_config("dqn")
    assert make_config("a2c", gamma=0.99).horizon_s(agent_hz=10.0) == pytest.approx(10.0)


def test_the_networks_compute_exactly_what_calling_their_layers_computes():
    torch.manual_seed(0)
    model = ActorCritic(11, 4, NetworkConfig(hidden=(32, 16)))
    obs = torch.randn(64, 11)
    distribution, values = model.actor(obs), model.critic(obs)
    # The reference: every layer called as a module, the way nn.Sequential evaluates them.
    features = torch.nn.Sequential.forward(model.actor.trunk, obs)
    std = torch.nn.functional.softplus(model.actor.std(features)) + model.actor.min_std
    assert torch.equal(distribution.mean, model.actor.mean(features))
    assert torch.equal(distribution.stddev, std)
    trunk, head = model.critic.net
    assert torch.equal(values, head(torch.nn.Sequential.forward(trunk, obs)).squeeze(-1))
    values.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.critic.parameters())


@pytest.mark.parametrize(("norm", "size"), [("squared", torch.square), ("l1", torch.abs)])
def test_caps_measures_the_change_of_the_mean_action_by_its_norm(norm, size):
    torch.manual_seed(0)
    model = ActorCritic(11, 4, NetworkConfig())
    obs, next_obs = torch.randn(32, 11), torch.randn(32, 11)
    config = OnPolicyConfig(temporal_smoothness=2.0, spatial_smoothness=0.0, smoothness_norm=norm)
    change = model.actor(obs).mean - model.actor(next_obs).mean
    expected = 2.0 * size(change).sum(-1).mean()
    assert smoothness_penalty(model, obs, next_obs, config).item() == pytest.approx(expected.item())


def test_l1_caps_weighs_small_changes_more_than_squared_caps():
    torch.manual_seed(0)
    model = ActorCritic(11, 4, NetworkConfig())
    obs = torch.randn(32, 11)
    next_obs = obs + 1e-3 * torch.randn(32, 11)  # a policy holding its target: small moves
    penalties = {
        norm: smoothness_penalty(
            model, obs, next_obs, OnPolicyConfig(spatial_smoothness=0.0, smoothness_norm=norm)
        ).item()
        for norm in ("squared", "l1")
    }
    assert penalties["l1"] > 100 * penalties["squared"] > 0


def test_an_unknown_smoothness_norm_is_refused():
    with pytest.raises(ValueError, match="smoothness_norm must be one of"):
        OnPolicyConfig(smoothness_norm="l2")


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("learning_rate", float("nan")),
        ("max_grad_norm", float("inf")),
        ("ent_coef", -0.01),
        ("vf_coef", float("nan")),
        ("temporal_smoothness", float("nan")),
        ("spatial_smoothness", -1.0),
        ("spatial_noise", float("inf")),
    ],
)
def test_non_finite_or_negative_settings_are_refused(field, value):
    with pytest.raises(ValueError, match=f"{field} must be a finite number"):
        OnPolicyConfig(**{field: value})
