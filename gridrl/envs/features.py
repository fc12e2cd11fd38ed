"""An action's DC-predicted consequences, differentiable in torch: features for the critics (beyond the paper).

``ActionConsequences(problem, action_mode)`` maps the env's flat observation (raw; ``state`` reduces it to the
DC state, what the replay buffer keeps beside projected observations) and a batch of actions to what eq. 18 and
the DC network model predict they do:
each monitored element's loading after the action (flow / limit; above 1 is an overflow) and the change in
system losses. A critic that sees these learns the cliff of eq. 22 (a safe decision earns E1, an overflow
loses it) at its true place instead of smoothing it over the action space, and the actor's gradient runs
through the network's sensitivities. On ieee118 the predicted loadings agree with the AC power flow's to
about 0.02 (correlation 0.99, the overflow verdict on 97-99 % of random and near-optimal actions;
``tests/test_features.py``). The deployed actor does not use them: decisions still need the observation only.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.sparse import csr_matrix, identity
from torch import nn

from gridrl.envs.frequency_env import ACTION_MODES, observation_size
from gridrl.errors import InputError
from gridrl.grid.matpower import BR_R
from gridrl.scenarios.oracle import monitored_ptdf
from gridrl.scenarios.problem import ControlProblem

#: ``algo.critic_features`` choices: none (the paper's critics) | dc (``ActionConsequences`` appended)
CRITIC_FEATURES = ("none", "dc")
#: ``greedy.objective`` choices (besides none): the reward critics | the DC model (``DCObjective``) | both
GREEDY_OBJECTIVES = ("critics", "dc", "critics_dc")


def observation_slices(grid) -> dict[str, slice]:
    """Where each quantity of ``observation_vector``'s layout sits in the flat observation."""
    widths = (
        ("bus_vm_pu", grid.n_bus),
        ("branch_p_from_pu", grid.n_branch),
        ("branch_q_from_pu", grid.n_branch),
        ("gen_p_pu", grid.n_gen),
        ("gen_q_pu", grid.n_gen),
        ("primary_response_pu", 1),
        ("freq_dev_hz", 1),
        ("monitored_loading_frac", grid.n_monitored),
    )
    return _layout(widths)


def dc_state_slices(n_gen: int, n_monitored: int) -> dict[str, slice]:
    """Where each quantity of ``ActionConsequences.state`` sits: the units' outputs (MW), the imbalance primary
    response covers (MW), every monitored element's flow (MW, as ``ControlProblem.monitored_flow_mw``), the
    signed P_from of each tie's branch (MW; 0 for flowgates), the losses' gradient in the units' outputs (MW
    per MW) and the branch row out of service (-1: none)."""
    widths = (
        ("gen_p_mw", n_gen),
        ("imbalance_mw", 1),
        ("monitored_flow_mw", n_monitored),
        ("tie_p_mw", n_monitored),
        ("loss_gradient", n_gen),
        ("branch_outage", 1),
    )
    return _layout(widths)


def _layout(widths: tuple[tuple[str, int], ...]) -> dict[str, slice]:
    """Consecutive slices of a flat vector, one per (name, width) in order."""
    out, start = {}, 0
    for name, width in widths:
        out[name] = slice(start, start + width)
        start += width
    return out


def outage_factors(problem: ControlProblem, rows) -> dict[str, np.ndarray]:
    """The DC model of single-branch outages, for the branch rows ``rows``: ``outage_ptdf`` (len(rows) + 1, n_gen),
    each branch's PTDF in the units' injections; ``outage_lodf`` (len(rows) + 1, n_monitored), how much of a
    branch's flow lands on each monitored quantity when it goes out (LODF_mk = PTDF_m,fk-tk / (1 - PTDF_k,fk-tk));
    row 0 of both is zero (no outage); ``outage_index`` (n_branch + 1,), a state's ``branch_outage`` + 1 -> its
    row (0 for none and for branches not in ``rows``). The monitored PTDF with branch k out is then
    ``mon_ptdf + outer(outage_lodf[k], outage_ptdf[k])``, what ``monitored_ptdf(problem, outage=k)`` solves."""
    g, rows = problem.grid, np.asarray(rows, dtype=np.int64)
    index = np.zeros(g.n_branch + 1, dtype=np.int64)
    index[rows + 1] = np.arange(1, len(rows) + 1)
    ptdf = np.zeros((len(rows) + 1, g.n_gen))
    lodf = np.zeros((len(rows) + 1, g.n_monitored))
    if len(rows):
        select = csr_matrix((np.ones(len(rows)), (np.arange(len(rows)), rows)), shape=(len(rows), g.n_branch))
        branch = monitored_ptdf(problem, branch_weights=select)  # (len(rows), n_bus)
        monitored = monitored_ptdf(problem)  # (n_monitored, n_bus)
        f, t = g.branch_from_bus[rows], g.branch_to_bus[rows]
        self_share = branch[np.arange(len(rows)), f] - branch[np.arange(len(rows)), t]  # (len(rows),)
        lodf[1:] = (monitored[:, f] - monitored[:, t]).T / (1.0 - self_share)[:, None]
        ptdf[1:] = branch[:, g.gen_bus]
    return {"outage_ptdf": ptdf, "outage_lodf": lodf, "outage_index": index}


class ActionConsequences(nn.Module):
    """(B, n_monitored + 1) features of (B, state_size) DC states (``state`` of raw observations) and
    (B, n_actions) actions in [-1, 1].

    Columns: the DC-predicted loading of every monitored element after the action minus 1 (0 at the limit),
    then the predicted change in losses in units of 100 MW. The setpoints before primary response are
    recovered from the observed outputs and the droop shares, eq. 18 (and, in ``benchmark_residual`` mode,
    the proportional cover of what it leaves) gives the new ones, and the DC PTDF of the network the state was
    solved on moves the observed flows by the change of every unit's output: the intact network's, or with a
    branch out of service (the branch an observation shows without any flow) the intact PTDF corrected by that
    branch's outage distribution factors, for the grid's outage candidates when its scenarios take branches
    out (``scenario.line_outage_probability`` > 0); the loss terms keep the intact network's sensitivities.
    Ties count |P_from|, flowgates the signed sum, as ``ControlProblem.monitored_flow_mw``. Grids with
    controllable loads are refused (the observation does not carry the load a shed share applies to).
    """

    def __init__(self, problem: ControlProblem, action_mode: str = "benchmark_residual"):
        super().__init__()
        g = problem.grid
        if action_mode not in ACTION_MODES:
            raise InputError(f"env.action_mode: {action_mode!r} is not one of {', '.join(ACTION_MODES)}")
        if len(g.controllable_loads):
            raise InputError(
                f"algo.critic_features=dc: {g.name} has {len(g.controllable_loads)} controllable loads; the "
                "features cover re-dispatch only (use critic_features=none)"
            )
        self.residual = action_mode == "benchmark_residual"
        self.base_mva = float(g.base_mva)
        self.beta_mw_per_hz = float(problem.engine.beta_mw_per_hz)  # droop and load damping, the whole grid
        self.obs_size = observation_size(g)
        self.slices = observation_slices(g)
        self.state_slices = dc_state_slices(g.n_gen, len(problem.limit_mw))
        beta = problem.engine.beta_gen_mw_per_hz
        plant = g.plant_of_gen
        p_min, p_max = g.gen_p_min_mw, g.gen_p_max_mw
        # the units an action or the cover can move from their observed outputs: a plant's, any with a range, any
        # with a droop share (case4661: 724 of 1,176; the others are out of service); the model works on them only
        moving = np.flatnonzero((plant >= 0) | (p_max > p_min) | (beta > 0))
        branch_ptdf = monitored_ptdf(problem, branch_weights=identity(g.n_branch, format="csr"))[:, g.gen_bus]
        moving_ptdf = branch_ptdf[:, moving]
        r_pu = np.where(g.branch_in_service, g.case.branch[:, BR_R], 0.0)
        tie = problem.is_tie
        buffers = {
            "moving": moving,
            "droop_share": (beta / beta.sum())[moving],
            "p_min_mw": p_min[moving],
            "p_max_mw": p_max[moving],
            "plant_index": np.clip(plant[moving], 0, None),
            "in_plant": plant[moving] >= 0,
            "mon_ptdf": monitored_ptdf(problem)[:, g.gen_bus[moving]],  # (n_monitored, n_moving): MW per MW
            "branch_ptdf": branch_ptdf,  # (n_branch, n_gen): the state's loss gradient reads every unit's
            "branch_r_pu": r_pu,
            "limit_mw": problem.limit_mw,
            "is_tie": tie,
            "tie_branch": np.where(tie, problem.tie_branch, 0),
            # (n_moving, n_moving) MW of losses per MW^2 of the units' moves: PTDF^T diag(r) PTDF / base
            "loss_hessian": moving_ptdf.T @ (r_pu[:, None] * moving_ptdf) / float(g.base_mva),
        }
        outages = outage_factors(problem, g.outage_candidate_rows() if g.scenario.line_outage_probability else [])
        outages["outage_ptdf"] = outages["outage_ptdf"][:, moving]
        buffers.update(outages)
        buffers["in_service"] = g.branch_in_service
        for name, value in buffers.items():
            value = np.ascontiguousarray(value)  # Ray's weight sync sends contiguous tensors only
            dtype = torch.long if value.dtype.kind in "iu" else torch.bool if value.dtype == bool else torch.float32
            self.register_buffer(name, torch.tensor(value, dtype=dtype), persistent=False)

    @property
    def n_features(self) -> int:
        return int(self.limit_mw.shape[0]) + 1

    @property
    def state_size(self) -> int:
        """Width of ``state``'s output."""
        return self.state_slices["branch_outage"].stop

    def state(self, observation: torch.Tensor) -> torch.Tensor:
        """(B, state_size) DC state of (B, obs_size) raw observations (layout ``dc_state_slices``): all that
        ``predict_state`` reads, a seventh of activsg2000's observation, so that a replay buffer of projected
        observations can keep it beside them."""
        s = self.slices
        gen_p = observation[..., s["gen_p_pu"]] * self.base_mva
        imbalance = observation[..., s["primary_response_pu"]] * self.base_mva
        flow = observation[..., s["monitored_loading_frac"]] * self.limit_mw
        branch_p = observation[..., s["branch_p_from_pu"]] * self.base_mva
        tie_p = torch.where(self.is_tie, branch_p[..., self.tie_branch], torch.zeros_like(flow))
        # d(losses)/d(move) at move 0, MW per MW of each unit: 2 sum_b r_b p_b PTDF_bg / base
        loss_gradient = (2.0 * self.branch_r_pu * branch_p) @ self.branch_ptdf / self.base_mva
        # a branch in service in the case that carries no flow at all (P and Q both exactly 0) is out
        dead = self.in_service & (branch_p == 0) & (observation[..., s["branch_q_from_pu"]] == 0)
        outage = torch.where(dead.any(-1), dead.int().argmax(-1), -1).to(observation.dtype).unsqueeze(-1)
        return torch.cat([gen_p, imbalance, flow, tie_p, loss_gradient, outage], dim=-1)

    def setpoints_mw(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(observed outputs, setpoints after the action), both (B, n_moving) MW, of a DC ``state``: the units
        ``moving`` lists (the others keep their outputs)."""
        s = self.state_slices
        gen_p = state[..., s["gen_p_mw"]][..., self.moving]
        imbalance = state[..., s["imbalance_mw"]]  # (B, 1)
        before = gen_p - self.droop_share * imbalance
        up = (self.p_max_mw - before).clamp_min(0.0)
        down = (before - self.p_min_mw).clamp_min(0.0)
        share = torch.where(self.in_plant, action[..., self.plant_index], torch.zeros_like(before))
        after = before + share * torch.where(share >= 0, up, down)
        if self.residual:
            rest = imbalance - (after - before).sum(-1, keepdim=True)
            headroom = torch.where(
                rest >= 0, (self.p_max_mw - after).clamp_min(0.0), (after - self.p_min_mw).clamp_min(0.0)
            )
            total = headroom.sum(-1, keepdim=True)
            fraction = (rest.abs() / total.clamp_min(1e-6)).clamp(max=1.0)
            after = after + torch.sign(rest) * fraction * headroom
        return gen_p, after

    def loading_frac(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, n_monitored) DC-predicted loading (flow / limit) of every monitored element after the action."""
        gen_p, after = self.setpoints_mw(state, action)
        return self._loading_frac(state, after - gen_p)

    def _loading_frac(self, state: torch.Tensor, move_mw: torch.Tensor) -> torch.Tensor:
        s = self.state_slices
        flow, tie_p = state[..., s["monitored_flow_mw"]], state[..., s["tie_p_mw"]]
        shift = move_mw @ self.mon_ptdf.T
        if len(self.outage_lodf) > 1:  # the outage's correction: LODF_mk times the move's flow on branch k
            k = self.outage_index[state[..., s["branch_outage"].start].long().clamp_min(-1) + 1]
            shift = shift + self.outage_lodf[k] * (move_mw * self.outage_ptdf[k]).sum(-1, keepdim=True)
        tie_flow = (tie_p + shift).abs() + flow - tie_p.abs()
        return torch.where(self.is_tie, tie_flow, flow + shift) / self.limit_mw

    def predict(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """One pass of eq. 18 and the DC model on a DC ``state``: (B, n_monitored) loading (flow / limit) of every
        monitored element, (B,) change in losses (MW) and (B,) steady-state frequency deviation (Hz) after the
        action. Losses: sum_b r_b ((p_b + shift_b)^2 - p_b^2) / base, i.e. the state's gradient times the move
        plus the move's quadratic form on the network (``loss_hessian``). The frequency: the setpoints' move from
        the observed outputs (which already hold primary response, the droop shares summing to 1) less the change
        in losses is the surplus that droop and load damping share, so a re-dispatch that covers the imbalance and
        lowers losses by x MW raises f by x / beta."""
        gen_p, after = self.setpoints_mw(state, action)
        move = after - gen_p
        gradient = state[..., self.state_slices["loss_gradient"]][..., self.moving]
        loss_change_mw = (move * (gradient + move @ self.loss_hessian)).sum(-1)
        freq_dev_hz = (move.sum(-1) - loss_change_mw) / self.beta_mw_per_hz
        return self._loading_frac(state, move), loss_change_mw, freq_dev_hz

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, n_features) critic features of a DC ``state``: every monitored element's predicted loading minus 1,
        then the predicted change in losses in units of 100 MW."""
        loading, loss_change_mw, _ = self.predict(state, action)
        return torch.cat([loading - 1.0, loss_change_mw.unsqueeze(-1) / 100.0], dim=-1)


class DCObjective(nn.Module):
    """(B,) DC-model objective of (B, state_size) DC states (``ActionConsequences.state``) and (B, n_actions)
    actions, in eq. 22's reward units, lower is better: the predicted change in losses / E2 (eq. 22's safe reward
    moves by minus it) plus ``penalty`` x the squared excess of every monitored element's predicted loading (flow /
    limit) over ``margin`` and of the predicted frequency deviation (|delta f| / ``freq_tolerance_hz``) over
    ``freq_margin`` (None: no frequency term). What the greedy improvement may optimise in place of the reward
    critics (``greedy.objective``): the DC loss change follows the AC power flow's at correlation 0.997 on ieee118,
    where a critic learns it from noisy samples across eq. 22's cliff. The frequency term matters because a
    re-dispatch that covers the imbalance and lowers losses by x MW leaves a surplus of x MW: on ieee118 the loss
    reductions the DC model finds (40 MW and more) use up the 0.02 Hz."""

    def __init__(
        self,
        consequences: ActionConsequences,
        e2: float,
        margin: float,
        penalty: float,
        freq_tolerance_hz: float,
        freq_margin: float | None,
    ):
        super().__init__()
        self.consequences, self.e2, self.margin, self.penalty = consequences, float(e2), float(margin), float(penalty)
        self.freq_tolerance_hz, self.freq_margin = float(freq_tolerance_hz), freq_margin

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        loading, loss_change_mw, freq_dev_hz = self.consequences.predict(state, action)
        excess = loading - self.margin
        if self.freq_margin is not None:
            frequency = freq_dev_hz.abs() / self.freq_tolerance_hz
            excess = torch.cat([excess, (frequency - self.freq_margin).unsqueeze(-1)], dim=-1)
        return loss_change_mw / self.e2 + self.penalty * excess.clamp_min(0.0).square().sum(-1)
