"""B.3 noise models: statistics, pixel range and clipping, freeze lengths, seeding, and their use in GraspEnv."""

from __future__ import annotations

import numpy as np
import pytest

from grabdata.errors import InputError
from grabdata.sim.noise import Noise, NoiseConfig


def test_gaussian_std_recovered():
    n = Noise(NoiseConfig(proprio_std=0.1, points_std=0.02, action_std=0.05, seed=1))
    x = n.proprio(np.zeros(200_000))
    assert abs(x.mean()) < 1e-3 and x.std() == pytest.approx(0.1, rel=0.01)
    p = n.points(np.ones((50_000, 3)))
    assert p.shape == (50_000, 3)
    np.testing.assert_allclose((p - 1).std(0), 0.02, rtol=0.02)
    a = n.action(np.zeros(100_000))
    assert a.std() == pytest.approx(0.05, rel=0.02)
    edge = n.action(np.ones(10_000))  # noise at the limit is clipped back into [-1, 1]
    assert edge.max() == 1.0 and edge.min() >= -1.0 and (edge < 1).mean() == pytest.approx(0.5, abs=0.03)


def test_zero_std_is_identity():
    n = Noise(NoiseConfig(proprio_std=0.0, points_std=0.0, action_std=0.0, pixel=0))
    x = np.arange(5.0)
    assert n.proprio(x) is x and n.points(x) is x and n.action(x) is x
    img = np.full((4, 4, 3), 7, np.uint8)
    assert n.pixels(img) is img


def test_pixel_perturbation_range_and_clipping():
    n = Noise(NoiseConfig(pixel=5, seed=2))
    mid = n.pixels(np.full((64, 64, 3), 100, np.uint8))
    assert mid.dtype == np.uint8
    d = mid.astype(int) - 100
    assert d.min() == -5 and d.max() == 5 and set(np.unique(d)) == set(range(-5, 6))
    assert abs(d.mean()) < 0.1
    lo = n.pixels(np.zeros((64, 64, 3), np.uint8))
    hi = n.pixels(np.full((64, 64, 3), 255, np.uint8))
    assert lo.min() == 0 and lo.max() == 5 and hi.min() == 250 and hi.max() == 255
    assert (lo == 0).mean() == pytest.approx(6 / 11, abs=0.03)  # -5..0 all clip to 0


def _runs(flags):
    runs, k = [], 0
    for f in flags:
        if f:
            k += 1
        elif k:
            runs.append(k)
            k = 0
    return runs


def test_track_freeze_lengths_and_rate():
    cfg = NoiseConfig(track_failure_rate=0.02, track_freeze_frames=20, seed=3)
    n = Noise(cfg)
    flags = [n.track_frozen() for _ in range(40_000)]
    runs = _runs(flags)
    assert runs and all(r % 20 == 0 for r in runs)  # back-to-back freezes join into multiples of 20
    starts = sum(r // 20 for r in runs)
    unfrozen = len(flags) - sum(flags)
    assert starts / (unfrozen + starts) == pytest.approx(0.02, rel=0.15)
    assert not any(Noise(NoiseConfig(track_failure_rate=0.0)).track_frozen() for _ in range(1000))


def test_seeded_streams():
    cfg = NoiseConfig(seed=5)
    a, b = Noise(cfg, seed=1), Noise(cfg, seed=1)
    np.testing.assert_array_equal(a.proprio(np.zeros(10)), b.proprio(np.zeros(10)))
    c = Noise(cfg, seed=2)
    assert not np.array_equal(Noise(cfg, seed=1).proprio(np.zeros(10)), c.proprio(np.zeros(10)))
    a.reseed(1)
    np.testing.assert_array_equal(a.proprio(np.zeros(10)), Noise(cfg, seed=1).proprio(np.zeros(10)))


@pytest.mark.parametrize("kw", [{"proprio_std": -1.0}, {"pixel": 2.5}, {"track_failure_rate": 1.5},
                                {"track_freeze_frames": 0}, {"action_std": float("nan")}])
def test_bad_config_is_input_error(kw):
    with pytest.raises(InputError, match="NoiseConfig"):
        NoiseConfig(**kw)


def test_env_noise_deterministic_and_perturbs():
    from grabdata.sim.env import GraspEnv

    clean = GraspEnv("cubesmall", render=False)
    noisy = [GraspEnv("cubesmall", render=False, noise=NoiseConfig(seed=9, track_failure_rate=0.5)) for _ in range(2)]
    outs = []
    for env in [clean, *noisy]:
        obs, _ = env.reset(seed=4)
        seq = [obs["proprio"]]
        for _ in range(3):
            obs, *_ = env.step(np.zeros(30, np.float32))
            seq.append(np.concatenate([obs["proprio"], obs["distances"]]))
        outs.append(seq)
    for x, y in zip(outs[1], outs[2]):
        np.testing.assert_array_equal(x, y)
    diff = outs[1][0] - outs[0][0]
    assert 0.003 < diff[:30].std() < 0.03  # proprio_std 0.01 on the joint positions
