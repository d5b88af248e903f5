import json

import numpy as np
import pytest
import torch

from deformpam_toys import assign_modes, toy_states
from hardware.tasks import get_task
from policy.checkpoint import CheckpointError
from policy.config import ModelConfig, from_dict, to_dict
from policy.data import AugmentConfig, SLSample, SLState, augment, collate, prepare_states, split_by_trial
from policy.model import DiffusionPolicy
from policy.normalize import Normalizer
from policy.train_sl import CPU_DEFAULT_EPOCHS, TrainConfig, lr_at, train


def tiny_cfg(**kw) -> TrainConfig:
    base = dict(batch_size=4, lr=3e-3, model=ModelConfig.tiny(), val_fraction=0.0, progress=False,
                save_every=10_000, ema_decay=None, warmup_steps=10, augment=AugmentConfig.none(), device="cpu")
    base.update(kw)
    return TrainConfig(**base)


def test_overfits_a_tiny_dataset(tmp_path):
    """Four strips, one right action each: the policy must learn to put its samples on each state's label."""
    states = toy_states("rope", 4, bimodal=False, n_points=400, seed=0)
    summary = train(states, "rope", tmp_path, tiny_cfg(epochs=400))
    hist = json.loads((tmp_path / "train_state.json").read_text())["history"]
    assert hist[-1]["train_loss"] < 0.1 * hist[0]["train_loss"]
    pol = DiffusionPolicy.load(tmp_path, "rope", device="cpu")
    for s in states:
        c = pol.propose(s.points, 32, seed=0)
        err = np.linalg.norm(c.points - s.actions[0], axis=-1).mean(-1)
        # A policy that ignored the cloud would be ~0.2 m off (strips are 0.2-0.4 m long, anywhere).
        assert np.median(err) < 0.04, f"median error {np.median(err):.3f} m"
    assert summary["steps"] == 400 and summary["states_train"] == 4


def test_learns_a_bimodal_distribution_without_collapse(tmp_path):
    """Both ends of a strip are right: each must get at least 30 % of 200 samples, near the mode."""
    base = toy_states("rope", 1, bimodal=True, n_points=400, seed=3)[0]
    states = [SLSample.from_actions(base.points, base.actions, trial=i) for i in range(8)]
    train(states, "rope", tmp_path, tiny_cfg(epochs=400, batch_size=8))
    pol = DiffusionPolicy.load(tmp_path, "rope", device="cpu")
    c = pol.propose(base.points, 200, seed=1)
    idx, dist = assign_modes(c.points, base.modes)
    share = np.bincount(idx, minlength=2) / 200
    assert share.min() >= 0.30, f"mode shares {share}"
    assert (dist < 0.06).mean() >= 0.6, f"only {(dist < 0.06).mean():.2f} of samples near a mode"


def test_resume_continues_exactly(tmp_path):
    states = toy_states("rope", 6, n_trials=3, n_points=300, seed=1)
    cfg = tiny_cfg(epochs=4, save_every=2, val_fraction=0.34, ema_decay=0.99, augment=AugmentConfig())
    full = train(states, "rope", tmp_path / "full", cfg)
    # Stop after 2 epochs, then resume to 4 with the same config.
    train(states, "rope", tmp_path / "part", tiny_cfg(**{**cfg.__dict__, "epochs": 2}))
    part = train(states, "rope", tmp_path / "part", cfg)
    assert part["resumed_from_epoch"] == 2
    assert part["net_digest"] == full["net_digest"]
    assert part["model_id"] == full["model_id"]
    assert part["final_val_loss"] == pytest.approx(full["final_val_loss"], rel=1e-6)
    assert (tmp_path / "part" / "loss.png").stat().st_size > 1000


def test_resume_refuses_another_model_shape(tmp_path):
    states = toy_states("rope", 3, n_points=300, seed=1)

    class Dataset:  # anything with a ``states`` attribute, like sessions' SLDataset
        pass

    ds = Dataset()
    ds.states = tuple(states)
    assert train(ds, "rope", tmp_path, tiny_cfg(epochs=1))["states_train"] == 3
    with pytest.raises(CheckpointError, match=r"field 'model\.d_model'"):
        train(states, "rope", tmp_path, tiny_cfg(epochs=2, model=ModelConfig.tiny(d_model=48)))
    with pytest.raises(CheckpointError, match=r"task 'rope', not 'tshirt'"):
        train(states, "tshirt", tmp_path, tiny_cfg(epochs=2))
    # Naming no model resumes with the checkpoint's own.
    assert train(states, "rope", tmp_path, tiny_cfg(epochs=2, model=None))["resumed_from_epoch"] == 1


def test_validation_holds_out_whole_trials():
    states = toy_states("rope", 20, n_trials=10, seed=0)
    tr, va = split_by_trial(states, 0.2, seed=0)
    assert len(va) == 4 and len(tr) == 16
    assert not {states[i].key for i in tr} & {states[i].key for i in va}
    assert split_by_trial(states, 0.2, seed=0) == (tr, va)
    one = toy_states("rope", 3, n_trials=1, seed=0)
    assert split_by_trial(one, 0.5, seed=0)[1] == []  # a single trial is never held out
    # A split given with the states (sessions computes one) is used as given.
    given = [SLSample(s.points, s.a0, s.auxiliary, s.key, split="validation" if i == 0 else "train")
             for i, s in enumerate(states)]
    assert split_by_trial(given, 0.2, seed=0) == (list(range(1, 20)), [0])


def test_augmentation_moves_cloud_and_actions_together():
    s = toy_states("rope", 1, seed=5)[0]
    prep = prepare_states([s], Normalizer.for_task(get_task("rope")))[0]
    rng = np.random.default_rng(0)
    pts, acts, centre = augment(prep.points, prep.actions, AugmentConfig(rotate_deg=180, translate_m=0.05), 0.4, True,
                                rng, prep.centre)
    np.testing.assert_array_equal(centre, prep.centre)  # a shift models an error in the centre: it stays
    # Every distance between cloud points and action points is preserved (a rigid motion of both).
    before = np.linalg.norm(prep.points[:50, None] - prep.actions.reshape(-1, 3)[None], axis=-1)
    after = np.linalg.norm(pts[:50, None] - acts.reshape(-1, 3)[None], axis=-1)
    np.testing.assert_allclose(after, before, atol=1e-5)
    assert not np.allclose(pts, prep.points)


def test_fling_swap_only_for_unordered_primitives():
    acts = np.arange(2 * 2 * 3 * 50, dtype=np.float32).reshape(100, 2, 3)
    pts = np.zeros((10, 3), np.float32)
    cfg = AugmentConfig(rotate_deg=0, translate_m=0, swap_unordered=True)
    _, a, _ = augment(pts, acts, cfg, 0.5, ordered=False, rng=np.random.default_rng(0), centre=np.zeros(2))
    swapped = np.all(a == acts[:, ::-1], axis=(1, 2))
    assert 20 < swapped.sum() < 80 and np.all(swapped | np.all(a == acts, axis=(1, 2)))
    _, b, _ = augment(pts, acts, cfg, 0.5, ordered=True, rng=np.random.default_rng(0), centre=np.zeros(2))
    np.testing.assert_array_equal(b, acts)
    assert AugmentConfig.for_task(get_task("granular")).rotate_deg == 0  # T fixed on the table


def test_the_piles_mirror_is_the_tables_and_maps_the_task_onto_itself():
    """The pile's T and workspace are symmetric about x = 0, so a state mirrored there (cloud, actions and
    the centre feature, i.e. every point in the table's frame) is a state of the same task; no other task
    may mirror but the rope (its circle goes with the rope), and training that does not draws nothing more
    (it is unchanged)."""
    from hardware.errors import ConfigError
    from hardware.targets import in_letter_t

    task = get_task("granular")
    assert task.mirror_x and AugmentConfig.for_task(task, mirror=True).mirror_x
    assert not AugmentConfig.for_task(task).mirror_x  # opt-in (docs/decisions/0094)
    with pytest.raises(ConfigError, match="not symmetric"):
        AugmentConfig.for_task(get_task("tshirt"), mirror=True)
    rope = AugmentConfig.for_task(get_task("rope"), canonical_yaw=True, mirror=True)
    assert rope.mirror_x and rope.rotate_deg > 0  # the rope turns and mirrors
    t = task.target_points()[:, :2]
    assert in_letter_t(t * [-1.0, 1.0]).mean() > 0.99
    np.testing.assert_allclose(np.array(task.workspace.lo[:2]), -np.array(task.workspace.hi[:2]))
    s = toy_states("granular", 1, seed=3)[0]
    norm = Normalizer.for_task(task)
    prep = prepare_states([s], norm)[0]
    cfg = AugmentConfig(rotate_deg=0, translate_m=0, mirror_x=True)
    seen = set()
    for k in range(8):
        pts, acts, centre = augment(prep.points, prep.actions, cfg, norm.xy_scale, True, np.random.default_rng(k),
                                    prep.centre)
        flipped = not np.allclose(pts, prep.points)
        seen.add(flipped)
        if flipped:  # every point in the table's frame (normalised + centre) is the world mirror image
            world = lambda p, c: p[..., :2] + c  # noqa: E731
            np.testing.assert_allclose(world(pts, centre), world(prep.points, prep.centre) * [-1, 1], atol=1e-6)
            np.testing.assert_allclose(world(acts, centre), world(prep.actions, prep.centre) * [-1, 1], atol=1e-6)
    assert seen == {True, False}
    off = AugmentConfig(rotate_deg=0, translate_m=0)
    a = np.random.default_rng(1)
    augment(prep.points, prep.actions, off, norm.xy_scale, True, a, prep.centre)
    assert a.random() == np.random.default_rng(1).random()


def test_states_with_different_label_counts_are_masked():
    a = SLSample.from_actions(np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32) * 0.1,
                              np.zeros((3, 2, 3), np.float32), trial=0)
    b = SLSample.from_actions(a.points, np.ones((10, 2, 3), np.float32) * 0.1, trial=1)
    c = SLSample(a.points, np.zeros((2, 3), np.float32), np.zeros((0,), np.float32))  # K = 0
    assert isinstance(a, SLState)
    prep = prepare_states([a, b, c], Normalizer.for_task(get_task("rope"), 256))
    batch = collate(prep, 256, np.random.default_rng(0), None, 0.4, True)
    assert batch.actions.shape == (3, 10, 2, 3)
    assert batch.mask.sum().item() == 14 and batch.mask[0, 3:].sum().item() == 0


def test_bad_states_are_named():
    bad = SLSample(np.zeros((10, 3), np.float32), np.zeros((2, 3), np.float32), np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match=r"state 0: auxiliary must have shape \(K, 2, 3\)"):
        prepare_states([bad], Normalizer.for_task(get_task("rope")))
    nan = SLSample(np.full((10, 3), np.nan, np.float32), np.zeros((2, 3), np.float32), np.zeros((0, 2, 3)))
    with pytest.raises(ValueError, match=r"state 0: points or actions contain NaN"):
        prepare_states([nan], Normalizer.for_task(get_task("rope")))


def test_schedule_defaults():
    cfg = TrainConfig().resolved(get_task("rope"), torch.device("cpu"))
    assert cfg.epochs == CPU_DEFAULT_EPOCHS and cfg.lr == 1e-3
    gpu = TrainConfig().resolved(get_task("rope"), torch.device("cuda"))
    assert gpu.epochs == 2000 and gpu.lr == 1e-4  # the paper's schedule
    assert TrainConfig(lr=3e-4).resolved(get_task("rope"), torch.device("cpu")).lr == 3e-4
    lrs = [lr_at(s, 1000, gpu) for s in range(1000)]
    assert max(lrs) == pytest.approx(1e-4) and lrs[0] < 1e-5 and lrs[-1] < 1e-7


def test_train_config_round_trips_through_json():
    cfg = TrainConfig(epochs=7, model=ModelConfig.tiny(), augment=AugmentConfig(rotate_deg=30)).resolved(
        get_task("tshirt"), torch.device("cpu"))
    back = from_dict(TrainConfig, json.loads(json.dumps(to_dict(cfg))))
    assert back == cfg


def test_warm_start_begins_from_the_given_weights_and_refuses_another_shape(tmp_path):
    states = toy_states("rope", 4, n_trials=2, n_points=300, seed=2)
    train(states, "rope", tmp_path / "a", tiny_cfg(epochs=2, val_fraction=0.0))
    src = DiffusionPolicy.load(tmp_path / "a")
    # lr 0 and no EMA: a warm-started run keeps the source's weights exactly, a cold one does not
    warm = train(states, "rope", tmp_path / "b", tiny_cfg(epochs=1, lr=0.0, ema_decay=None, val_fraction=0.0,
                                                           init_from=str(tmp_path / "a")))
    cold = train(states, "rope", tmp_path / "c", tiny_cfg(epochs=1, lr=0.0, ema_decay=None, val_fraction=0.0, seed=5))
    b = DiffusionPolicy.load(tmp_path / "b")
    assert all(torch.equal(v, b.net.state_dict()[k]) for k, v in src.net.state_dict().items())
    assert warm["net_digest"] != cold["net_digest"]
    assert warm["config"]["init_from"] == str(tmp_path / "a")
    with pytest.raises(CheckpointError, match=r"init_from checkpoint .*field 'model\.d_model'"):
        train(states, "rope", tmp_path / "d", tiny_cfg(epochs=1, model=ModelConfig.tiny(d_model=48),
                                                        init_from=str(tmp_path / "a")))


def test_low_noise_weight_scales_the_x0_error_by_clamped_snr():
    """The weight is clamp(SNR_t, 1, W) on each action's x0-MSE: 1 at high noise, W at the lowest."""
    from policy.diffusion import Diffusion
    from policy.train_sl import sl_loss

    pol = DiffusionPolicy("rope", ModelConfig.preset("tiny", get_task("rope")), device="cpu", seed=0)
    states = toy_states("rope", 2, n_points=300, seed=1)
    prep = prepare_states(states, pol.normalizer)
    batch = collate(prep, pol.model_config.n_points, np.random.default_rng(0), None, 0.4, True)
    diffusion = Diffusion(pol.diffusion_config)
    snr = diffusion.alphas_cumprod("cpu") / (1 - diffusion.alphas_cumprod("cpu"))
    noise = torch.randn(batch.actions.shape, generator=torch.Generator().manual_seed(0))
    for t_val, expect in ((99, 1.0), (0, 20.0), (20, float(snr[20].clamp(1, 20)))):
        t = torch.full(batch.actions.shape[:2], t_val)
        plain = sl_loss(pol.net, diffusion, batch, noise, t)
        weighted = sl_loss(pol.net, diffusion, batch, noise, t, low_noise_weight=20.0)
        assert float(weighted.detach()) == pytest.approx(expect * float(plain.detach()), rel=1e-4)
    with pytest.raises(ValueError, match="low_noise_weight"):
        TrainConfig(low_noise_weight=float("nan"))
