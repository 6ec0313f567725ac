"""Rigid fits: exact recovery, noise, a swapped pair, occlusion gaps — against a per-frame reference."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grabdata.fit.rigid import FLAG_FIT, FLAG_INTERPOLATED, fit_rigid, kabsch, slerp


def random_layout(rng, K=8):
    return rng.normal(scale=0.04, size=(K, 3))


def poses(rng, T):
    R = Rotation.random(T, random_state=int(rng.integers(1 << 31))).as_matrix()
    t = rng.uniform(-1, 1, size=(T, 3))
    return R, t


def observe(layout, R, t):
    return np.einsum("tij,kj->tki", R, layout) + t[:, None]


def rot_err_deg(Ra, Rb):
    return np.degrees(np.linalg.norm(Rotation.from_matrix(np.einsum("tji,tjk->tik", Ra, Rb)).as_rotvec(), axis=-1))


@pytest.mark.parametrize("K", [3, 4, 8, 20])
def test_exact_recovery_from_noise_free_markers(K):
    rng = np.random.default_rng(K)
    layout = random_layout(rng, K)
    R, t = poses(rng, 50)
    fit = fit_rigid(layout, observe(layout, R, t))
    np.testing.assert_allclose(fit.rotation, R, atol=1e-9)
    np.testing.assert_allclose(fit.translation, t, atol=1e-9)
    assert (fit.flag == FLAG_FIT).all() and fit.rms.max() < 1e-9


def test_kabsch_matches_a_per_frame_scipy_reference_with_weights():
    rng = np.random.default_rng(1)
    layout = random_layout(rng, 6)
    R, t = poses(rng, 20)
    obs = observe(layout, R, t) + rng.normal(scale=0.002, size=(20, 6, 3))
    w = rng.uniform(0.2, 1.0, size=(20, 6))
    Rk, tk, _ = kabsch(np.broadcast_to(layout, obs.shape), obs, w)
    for i in range(20):
        c = np.average(layout, axis=0, weights=w[i])
        ref, _ = Rotation.align_vectors(obs[i] - np.average(obs[i], axis=0, weights=w[i]), layout - c, weights=w[i])
        np.testing.assert_allclose(Rk[i], ref.as_matrix(), atol=1e-8)


def test_noisy_markers_recover_the_pose_within_noise():
    rng = np.random.default_rng(2)
    layout = random_layout(rng)
    R, t = poses(rng, 200)
    obs = observe(layout, R, t) + rng.normal(scale=0.001, size=(200, 8, 3))  # S.8: 1 mm
    fit = fit_rigid(layout, obs)
    assert np.linalg.norm(fit.translation - t, axis=1).mean() < 0.001
    assert rot_err_deg(fit.rotation, R).mean() < 2.0
    assert fit.used.all()  # noise is never mistaken for an outlier


def test_a_swapped_pair_and_a_mislabelled_marker_are_rejected():
    rng = np.random.default_rng(3)
    layout = random_layout(rng)
    R, t = poses(rng, 30)
    obs = observe(layout, R, t) + rng.normal(scale=0.0005, size=(30, 8, 3))
    obs[:10, [1, 4]] = obs[:10, [4, 1]]  # swapped labels
    obs[10:20, 6] += 0.05  # one marker 5 cm off (mislabelled)
    fit = fit_rigid(layout, obs)
    assert not fit.used[:10, 1].any() and not fit.used[:10, 4].any()
    assert not fit.used[10:20, 6].any() and fit.used[20:].all()
    assert np.linalg.norm(fit.translation - t, axis=1).max() < 0.002


def test_occlusion_gaps_are_interpolated_and_flagged():
    rng = np.random.default_rng(4)
    layout = random_layout(rng)
    T = 40
    angle = np.linspace(0, 1.2, T)
    R = Rotation.from_rotvec(angle[:, None] * np.array([0.0, 0.0, 1.0])).as_matrix()
    t = np.stack([np.linspace(0, 0.4, T), np.zeros(T), np.full(T, 0.9)], axis=1)
    obs = observe(layout, R, t)
    obs[15:25, 2:] = np.nan  # only two markers left: no rigid fit possible
    fit = fit_rigid(layout, obs)
    assert (fit.flag[15:25] == FLAG_INTERPOLATED).all() and (fit.flag[:15] == FLAG_FIT).all()
    assert np.isnan(fit.rms[15:25]).all()
    np.testing.assert_allclose(fit.translation, t, atol=1e-9)  # linear motion: linear interpolation is exact
    assert rot_err_deg(fit.rotation, R).max() < 1e-6  # constant-rate yaw: SLERP is exact


def test_slerp_endpoints_and_shortest_path():
    q0 = np.array([[1.0, 0, 0, 0]])
    q1 = -np.array([[np.cos(0.5), 0, 0, np.sin(0.5)]])  # same rotation, other hemisphere
    np.testing.assert_allclose(slerp(q0, q1, np.array([0.0])), q0)
    mid = slerp(q0, q1, np.array([0.5]))
    np.testing.assert_allclose(np.abs(mid), [[np.cos(0.25), 0, 0, np.sin(0.25)]], atol=1e-12)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"observed must be \(T, 8, 3\)"):
        fit_rigid(np.zeros((8, 3)), np.zeros((5, 7, 3)))


def test_self_layout_fits_a_body_without_a_known_layout():
    from scipy.spatial.transform import Rotation

    from grabdata.fit.rigid import self_layout

    rng = np.random.default_rng(4)
    body = rng.uniform(-0.4, 0.4, (6, 3)) * [1, 1, 0.01]
    T = 40
    R = Rotation.from_rotvec(np.outer(np.linspace(0, 0.3, T), [0, 0, 1])).as_matrix()
    t = np.stack([np.linspace(0, 0.1, T), np.zeros(T), np.full(T, 0.9)], 1)
    obs = np.einsum("tij,kj->tki", R, body) + t[:, None]
    obs[:10, 2] = np.nan  # no frame shows all six: marker 2 is placed from frames 10+,
    obs[10:, 0] = np.nan  # where the reference frame's marker 0 is gone
    layout = self_layout(obs)
    fit = fit_rigid(layout, obs)
    np.testing.assert_allclose(layout.mean(0), 0, atol=1e-12)
    pred = np.einsum("tij,kj->tki", fit.rotation, layout) + fit.translation[:, None]
    np.testing.assert_allclose(np.where(np.isfinite(obs), pred, np.nan), obs, atol=1e-9)
    with pytest.raises(ValueError, match="never seen"):
        bad = obs.copy()
        bad[:, 3] = np.nan
        self_layout(bad)
