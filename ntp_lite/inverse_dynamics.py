"""Actions for observation-only episodes inferred by an inverse-dynamics map (opt-in; a DEPARTURE from the paper).

The paper shows the student observation-only trajectories with a mask token [M] in place of the missing actions,
so they train the state prediction only. ``TrainConfig.action_free_actions = "inverse_dynamics"`` instead labels
every step t of such an episode that has a next observation with ``a_t = f(o_t, o_{t+1})``, fitted on the training
split's complete teacher episodes, and trains on those episodes as if complete (the way VPT uses unlabelled video).
``"inverse_dynamics_inputs"`` shows the inferred actions as the previous-action inputs only: their action targets
stay masked, the normalisation statistics are the mask token's run's, so the one change is [M] → ``f`` on the inputs.

Rule: ``f`` is linear in the standardised proprioception of both steps (gyro, gravity, joint positions and
velocities; the command field is left out, since the map is the servos' and the body's physics, not the intent),
fitted by ridge regression. Why: an action is a PD target held for one control step, so it is close to a linear
function of where the joints were and where they went, local physics that may carry over to gaits the complete
episodes never show (backward walking), where the student's action head, trained on forward walking only, has to
extrapolate. Measured (research log, "Backward episodes drawn like the teacher's, and actions inferred for them"):
the map's per-step error on backward episodes is close to its forward one, yet students trained on its labels lose
the backward walking the masked episodes give, and shown as inputs only they neither keep the forward walk nor
walk backward ("Staged training, and inferred actions as inputs only"), so the default stays the paper's mask token.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ntp_lite.layout import OBS_FIELDS

# the observation columns the map reads: everything after the command field
_FEATURES = slice(OBS_FIELDS["command"].stop, None)
INPUTS_ONLY = "inverse_dynamics_inputs"  # the meta["actions"] of labels shown as inputs, never imitated
RIDGE = 1e-3  # ridge weight per (standardised) feature, relative to the number of fitted pairs


def _pairs(obs: np.ndarray) -> np.ndarray:
    """(T, m) observations -> (T-1, 2·f) features [o_t, o_{t+1}] of each step that has a next observation."""
    o = np.asarray(obs, np.float64)[:, _FEATURES]
    return np.concatenate([o[:-1], o[1:]], axis=1)


def _labelled(episodes, frames=None):
    """(features, recorded actions) of every step of ``episodes`` that has an action and a next observation;
    ``frames(obs)`` (T-1,) bool keeps only some of them."""
    for e in episodes:
        if len(e.obs) < 2:
            continue
        keep = np.asarray(e.has_action, bool)[:-1]
        if frames is not None:
            keep = keep & frames(np.asarray(e.obs)[:-1])
        if keep.any():
            yield _pairs(e.obs)[keep], np.asarray(e.action, np.float64)[:-1][keep]


@dataclass(frozen=True)
class InverseDynamics:
    """``a_t = ((x - mean) / std) · weight + bias`` with ``x = [o_t, o_{t+1}]`` (see the module docstring)."""

    mean: np.ndarray
    std: np.ndarray
    weight: np.ndarray
    bias: np.ndarray

    @classmethod
    def fit(cls, episodes) -> InverseDynamics:
        """Ridge regression over every step of ``episodes`` that has an action and a next observation."""
        pairs = list(_labelled(episodes))
        if not pairs:
            raise ValueError("InverseDynamics.fit: no episode has an action step with a next observation")
        x, y = np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
        mean, std = x.mean(0), x.std(0) + 1e-6
        z = (x - mean) / std
        y_mean = y.mean(0)
        weight = np.linalg.solve(z.T @ z + RIDGE * len(z) * np.eye(z.shape[1]), z.T @ (y - y_mean))
        return cls(mean=mean, std=std, weight=weight, bias=y_mean)

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """(T, m) observations -> (T-1, n) inferred actions of steps 0..T-2."""
        return self._apply(_pairs(obs))

    def _apply(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.mean) / self.std) @ self.weight + self.bias

    def rms_error(self, episodes, frames=None) -> np.ndarray:
        """Per-joint rms error [rad] of the inferred actions against the recorded ones over every labelled step of
        ``episodes`` with a next observation; ``frames(obs)`` (T-1,) bool keeps only some of them (e.g. backward)."""
        sq = [(self._apply(x) - y) ** 2 for x, y in _labelled(episodes, frames)]
        if not sq:
            raise ValueError("InverseDynamics.rms_error: no labelled step to compare")
        return np.sqrt(np.concatenate(sq).mean(0))

    def label(self, episode, targets: bool = True):
        """The episode with every step that has a next observation labelled (the last stays action-free);
        an episode that already has actions, or has fewer than 2 steps, is returned as it is. ``targets`` False marks
        the labels as inputs only (``meta["actions"] = INPUTS_ONLY``: :func:`action_targets` leaves them out)."""
        T = len(episode.obs)
        if T < 2 or np.any(episode.has_action):
            return episode
        action = np.zeros((T, self.weight.shape[1]), np.float32)
        action[:-1] = self.predict(episode.obs)
        return episode._replace(action=action, has_action=np.arange(T) < T - 1,
                                meta={**episode.meta, "actions": "inverse_dynamics" if targets else INPUTS_ONLY})


def action_targets(episodes) -> list[bool]:
    """Per episode: whether its actions are loss targets (False for labels :meth:`InverseDynamics.label` marked
    inputs only)."""
    return [e.meta.get("actions") != INPUTS_ONLY for e in episodes]
