"""Contact the policy can see (issue 23 item 2): `sim/contact.py` in real MuJoCo and the policy.

The three contact quantities computed from the recorded state equal the simulator's own
ground truth (`info["contact"]`), they tell the pin resting beside the bore from the pin
entering it where the state's existing squashed point difference cannot, and a policy with
`contact_scales` trains, saves, loads and acts on them.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpreg.ledger.errors import MpregError
from mpreg.sim.contact import CONTACT_NAMES, contact_features
from mpreg.sim.scripted_recovery import Disturbance, RecoveryDemonstrator, run_disturbed_episode


@pytest.fixture(scope="module")
def trace(seen_env):
    """Episode 0 of the recovery recipe: the pin lands beside the bore, lifts and enters."""
    tr: list[dict] = []
    demo = RecoveryDemonstrator(0, policy_hz=seen_env.config.policy_hz)
    run_disturbed_episode(seen_env, 0, Disturbance(1.0), demo, trace=tr)
    return tr


def _features(seen_env, t):
    return np.array(contact_features(t["state"].astype(np.float64), seen_env.state_names))


def test_features_are_the_simulators_depth_and_lateral_and_the_approach_force(seen_env, trace):
    names = list(seen_env.state_names)
    for t in trace:
        force, depth, lateral = _features(seen_env, t)
        assert depth == pytest.approx(t["depth_m"], abs=2e-5)
        assert lateral == pytest.approx(t["lateral_m"], abs=2e-5)
        assert force == t["state"][names.index("wrench_fz")]
    assert len(CONTACT_NAMES) == 3


def test_beside_the_bore_and_entering_it_differ(seen_env, trace):
    names = list(seen_env.state_names)
    beside = [t for t in trace if t["stage"] == "insert" and t["wrist_force_n"] > 0.5
              and t["depth_m"] <= 0.0005 and t["lateral_m"] > 0.002]  # fmt: skip
    entering = [t for t in trace if t["stage"] == "insert" and 0.0005 < t["depth_m"] < 0.003]
    assert beside and entering
    fb = np.array([_features(seen_env, t) for t in beside])
    fe = np.array([_features(seen_env, t) for t in entering])
    assert fb[:, 0].min() > 0.5 > np.abs(fe[:, 0]).max()  # pressing vs sliding in freely
    assert fb[:, 1].max() < 0.0005 < fe[:, 1].min()  # on the rim vs below it
    assert fb[:, 2].min() > 0.002 > 0.001 > fe[:, 2].max()  # off the axis vs on it
    # squashed as the preset does, the depth separates the two states by far more than the
    # state's existing plug-target height difference at its finest scale (tanh(dz / 1 cm))
    scale = 0.003
    dz = lambda t: t["state"][names.index("plug_z")] - t["state"][names.index("target_z")]  # noqa: E731
    gap_new = np.tanh(fe[:, 1] / scale).min() - np.tanh(fb[:, 1] / scale).max()
    gap_old = max(
        abs(np.tanh(dz(a) / 0.01) - np.tanh(dz(b) / 0.01)) for a in beside for b in entering
    )
    assert gap_new > 0.15 and gap_old < 0.1


def test_torch_and_numpy_agree_and_image_state_is_refused(seen_env, trace):
    import torch

    names = list(seen_env.state_names)
    s = np.stack([t["state"] for t in trace[::10]])
    a = np.stack(contact_features(s.astype(np.float64), names), axis=-1)
    b = torch.stack(contact_features(torch.tensor(s, dtype=torch.float64), names), dim=-1)
    assert np.allclose(a, b.numpy(), atol=1e-12)
    with pytest.raises(MpregError, match="contact features need the state entries wrench_fz"):
        contact_features(s[:, :9], names[:9])


def test_a_contact_policy_trains_loads_and_acts(tmp_path):
    from mpreg.policy.checkpoint import load_policy
    from mpreg.policy.config import PRESETS, PolicyConfig, preset
    from mpreg.policy.synthetic import make_demos
    from mpreg.policy.train import train
    from mpreg.sim.demos import load_demos, shipped_demos

    (shipped,) = [s for s in shipped_demos() if s.name == "seen-recovery-n15-seed0"]
    cfg = preset("smoke", iterations=3, policy={"contact_scales": [1.0, 0.003, 0.002]})
    plain = preset("smoke", iterations=3)
    assert "contact_scales" not in plain.to_dict()["policy"]  # older configs unchanged
    assert cfg.to_dict()["policy"]["contact_scales"] == [1.0, 0.003, 0.002]
    assert PRESETS["cpu-object-contact"]["policy"]["contact_scales"] == [1.0, 0.003, 0.002]
    with pytest.raises(MpregError, match="contact_scales"):
        PolicyConfig(contact_scales=(1.0, 0.0, 1.0))
    res = train(cfg, shipped.path, tmp_path / "c", "neither", seed=0, progress=False)
    ref = train(plain, shipped.path, tmp_path / "p", "neither", seed=0, progress=False)
    runner = load_policy(res.checkpoint)
    assert runner.meta["config"]["policy"]["contact_scales"] == [1.0, 0.003, 0.002]
    enc_c = runner.model.state_enc.net[0].in_features
    assert enc_c == load_policy(ref.checkpoint).model.state_enc.net[0].in_features + 3
    runner.reset(seed=0)
    act = runner.act({"state": load_demos(shipped.path).episodes[0]["state"][0]})
    assert act.shape == (11,) and np.all(np.isfinite(act))
    # a state without the plug and the target (as image policies see it) is refused
    with pytest.raises(MpregError, match="contact features need"):
        train(cfg, make_demos(n_episodes=2, length=30, seed=0), tmp_path / "s", "neither", 0,
              progress=False)  # fmt: skip
