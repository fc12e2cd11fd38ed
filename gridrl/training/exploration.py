"""Safe exploration for training (beyond the paper): the collector's actions screened by the DC network model.

``ScreenedExploration`` draws ``candidates`` actions per row (uniform in [-1, 1] during the random warm-up,
from the actor's tanh-Gaussian afterwards), predicts each one's monitored loadings with
``gridrl.envs.features.ActionConsequences`` and executes the first candidate with the fewest elements predicted
above ``margin`` x their limit. Where the first draw is predicted safe it is executed unchanged, so the executed
actions follow the exploration distribution restricted to the DC-safe set wherever one of the draws lies in it;
the replay buffer holds what was executed (off-policy SAC learns from it as from any behaviour policy).
Evaluation and the saved policy are the actor alone: the screen only changes which actions training tries.

Executed actions alone would leave the critics blind to the cliff of eq. 22 (an overflow loses E1): screened
runs of ieee118 fell from 99 % to 56 % evaluation success by 6.5k steps, the actor's mean drifting where no
experience said it overflows. With ``teach_loading`` set, every row also hands back one draw it rejected whose
DC-predicted loading reaches that value somewhere, with the reward and cost eq. 22 and eq. 13 give an overflow
(-D_overflow / E3, D_p taken as 0; the number of elements above their limit), all DC-predicted:
``Progress.collect`` stores it as a transition that was never executed. One-step episodes only (its next state
is unknown). On 512 warm-up rows of ieee39 / ieee118 (64 uniform draws each, 1.03) the AC power flow overflows on
100 / 99.4 % of the rejected draws, with the same number of elements on 98 / 97 %, and pays them -4.29 / -6.80
on average against the DC-predicted -4.06 / -6.63 (the difference is D_p, the change in losses).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import ProbabilisticActor

from gridrl.envs.features import ActionConsequences

#: ``exploration.name`` choices: none (the paper's exploration) | dc (``ScreenedExploration``)
SAFE_EXPLORATION = ("none", "dc")


class ScreenedExploration(TensorDictModuleBase):
    """A collector policy: ``observation`` (B, obs_size) raw -> ``action`` (B, n_actions) in [-1, 1].

    random_rows: rows still to be drawn uniformly (the collector's random warm-up, which this replaces:
    give the collector ``init_random_frames=0``). uniform: after the warm-up, this many uniform draws follow
    the actor's ``candidates`` (0: none), for rows where the actor's distribution has no draw predicted safe.
    ``rows`` / ``rows_unsafe`` count the rows screened and those where no candidate was predicted within the
    margin (the fewest-overflow one is executed).
    teach_loading (None: off) and e3 (MW^2 per unit of reward, eq. 22): the rejected draw written under
    ``rejected_action`` (B, n_actions) with ``rejected`` (B, 1) bool, ``rejected_reward`` and
    ``rejected_cost`` (B, 1).
    """

    def __init__(
        self,
        actor: ProbabilisticActor,
        consequences: ActionConsequences,
        n_actions: int,
        candidates: int = 64,
        margin: float = 0.93,
        random_rows: int = 0,
        uniform: int = 0,
        teach_loading: float | None = None,
        e3: float = 1.0e4,
    ):
        super().__init__()
        if candidates < 1 or not 0.0 < margin <= 1.0:
            raise ValueError(f"ScreenedExploration: candidates {candidates} must be >= 1, margin {margin} in (0, 1]")
        self.actor, self.consequences = actor, consequences
        self.teach_loading, self.e3 = teach_loading, float(e3)
        self.in_keys, self.out_keys = ["observation"], ["action"]
        if teach_loading is not None:
            self.out_keys += ["rejected_action", "rejected", "rejected_reward", "rejected_cost"]
        self.n_actions, self.candidates, self.margin = int(n_actions), int(candidates), float(margin)
        self.random_rows, self.uniform = int(random_rows), int(uniform)
        self.rows = self.rows_unsafe = 0

    def _uniform(self, draws: int, rows: int) -> torch.Tensor:
        """(draws, rows, n_actions) uniform in [-1, 1]."""
        return torch.rand(draws, rows, self.n_actions) * 2.0 - 1.0

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get("observation")
        lead, obs = observation.shape[:-1], observation.reshape(-1, observation.shape[-1])
        b, k = obs.shape[0], self.candidates
        if self.random_rows > 0:
            draws = self._uniform(k, b)
            self.random_rows -= b
        else:
            dist = self.actor.get_dist(tensordict.reshape(-1).select("observation"))
            draws = dist.sample((k,))  # (k, b, n_actions): one actor pass, k draws of its distribution
            if self.uniform:  # behind the actor's: taken only where none of the actor's is the fewest
                draws = torch.cat([draws, self._uniform(self.uniform, b)])
        state = self.consequences.state(obs)
        loading = self.consequences.loading_frac(state.expand(draws.shape[0], b, -1), draws)  # (draws, b, n_monitored)
        predicted = (loading > self.margin).sum(-1)
        pick = predicted.argmin(0)  # the first of the fewest
        self.rows += b
        self.rows_unsafe += int((predicted.min(0).values > 0).sum())
        rows = torch.arange(b)
        tensordict.set("action", draws[pick, rows].reshape(*lead, self.n_actions))
        if self.teach_loading is not None:
            overflowing = loading.amax(-1) >= self.teach_loading  # (k, b)
            first = overflowing.to(torch.int8).argmax(0)  # the first such draw (0 where there is none)
            over_mw = ((loading[first, rows] - 1.0) * self.consequences.limit_mw).clamp_min(0.0)
            for key, value in (
                ("rejected_action", draws[first, rows]),
                ("rejected", overflowing.any(0).unsqueeze(-1)),
                ("rejected_reward", -over_mw.pow(2).sum(-1, keepdim=True) / self.e3),
                ("rejected_cost", (over_mw > 0).sum(-1, keepdim=True).float()),
            ):
                tensordict.set(key, value.reshape(*lead, value.shape[-1]))
        return tensordict
