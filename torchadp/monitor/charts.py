"""What the online loop sends to a logger: scalar tags per run and the charts that group them."""

from __future__ import annotations

import collections
import math

from ..utils.indexing import index_of

#: the critic's HJB residual is also drawn as its mean over this many seconds
WINDOW_S = 1.0
#: a policy improvement's relative gain below this (float64's resolution) is drawn at it
GAIN_FLOOR = 1e-16
#: log10 of a zero lambda_min is drawn at this floor (TensorBoard has no -inf)
LOG10_FLOOR = -30.0
#: an estimate of at most this many entries is charted entry by entry; a larger one (a
#: generic regressor's C_hat: 864 entries at p = 108, n = 8) as its Frobenius norm alone
#: (``estimates/norm_C_hat``), where hundreds of charts would bury the convergence ones
ENTRY_CHARTS_MAX = 128


def _log10(value: float) -> float:
    return math.log10(value) if value > 10 ** LOG10_FLOOR else LOG10_FLOOR


def _entries(tag, values) -> dict:
    """``{tag/i: v}`` for a list, ``{tag/i_j: v}`` for a list of lists."""
    out = {}
    for i, row in enumerate(values):
        if isinstance(row, list):
            out.update({f"{tag}/{i}_{j}": v for j, v in enumerate(row)})
        else:
            out[f"{tag}/{i}"] = row
    return out


def _charted(values) -> bool:
    """Whether an estimate (a list, or a list of lists) is charted entry by entry."""
    return sum(len(v) if isinstance(v, list) else 1 for v in values) <= ENTRY_CHARTS_MAX


def _metrics(prefix, x, xd, e, u, C_hat, W_hat, ex1, ex2) -> dict:
    """Scalars of one run at one sample, from its values as Python lists and floats."""
    out = {}
    for name, values in (("C_hat", C_hat), ("W_hat", W_hat)):
        if _charted(values):
            out.update(_entries(f"{prefix}{name}", values))
        else:
            flat = [v for row in values for v in (row if isinstance(row, list) else [row])]
            out[f"{prefix}estimates/norm_{name}"] = math.sqrt(sum(v * v for v in flat))
    for name, sig in (("x", x), ("xd", xd), ("e", e), ("u", u)):
        out.update({f"{prefix}signals/{name}{i}": v for i, v in enumerate(sig)})
    for name, value in (("P1", ex1), ("P2", ex2)):
        out[f"{prefix}excitation/lambda_min_{name}"] = value
        out[f"{prefix}excitation/log10_lambda_min_{name}"] = _log10(value)
    return out


def _relative_errors(estimate, truth):
    """``||estimate - truth|| / ||truth||`` per leading index, ``estimate (R, b, ...)``."""
    size = float(truth.norm())
    error = (estimate - truth.to(estimate)).flatten(2).norm(dim=-1)
    return (error / (size if size > 0 else 1.0)).tolist()


def _convergence(prefix, diagnostics, lam1, window, errors) -> dict:
    """The truth-free convergence tags of one run at one sample, and the truth's where given.

    ``diagnostics``: name -> this sample's value; ``window``: the run's recent
    critic residuals (a deque), for their mean; ``errors``: ``{'C': e, 'W': e}``,
    the relative errors against a truth (those given).
    """
    out, tag = {}, f"{prefix}convergence/log10_"
    if "identifier_M" in diagnostics and lam1 > 0:
        out[tag + "identifier_error_bound"] = _log10(diagnostics["identifier_M"] / lam1)
    if "identifier_residual" in diagnostics:
        out[tag + "identifier_residual"] = _log10(diagnostics["identifier_residual"])
    if "critic_residual" in diagnostics:
        value = diagnostics["critic_residual"]
        window.append(value)
        out[tag + "critic_hjb_residual"] = _log10(value)
        out[tag + "critic_hjb_residual_mean"] = _log10(sum(window) / len(window))
    for key, error in errors.items():
        out[f"{prefix}truth/log10_relative_error_{key}"] = _log10(error)
    return out


def _truth_metrics(prefix, truth, names=("C_true", "W_true")):
    """The true values, logged at every logged step: a flat line beside each estimate.

    ``names``: the tags of ``C`` and ``W``; ``("C_hat", "W_hat")`` puts them under the
    estimates' own tags, for a run drawn beside the estimates.
    """
    out = {}
    for key, name in zip(("C", "W"), names):
        if key in truth and _charted(truth[key].tolist()):
            out.update(_entries(f"{prefix}{name}", truth[key].tolist()))
    return out


#: the convergence tags each diagnostic of :meth:`OnlineStep.diagnostics` gives
_CONVERGENCE = {"identifier_M": ["identifier_error_bound"],
                "identifier_residual": ["identifier_residual"],
                "critic_residual": ["critic_hjb_residual", "critic_hjb_residual_mean"]}


#: what each convergence chart shows, and what converged looks like there
CONVERGENCE_TITLES = {
    "identifier_error_bound": "log10 identifier error bound ||M1|| / lambda_min(P1) (Remark 3): "
                              "falls by orders and stays low",
    "identifier_residual": "log10 relative residual of the filtered regression (11): falls to "
                           "the noise level and stays",
    "critic_hjb_residual": "log10 relative HJB residual (33) of the critic's sample",
    "critic_hjb_residual_mean": "log10 relative HJB residual, mean over 1 s: falls and stays "
                                "low (stuck near 0: the critic is not learning)",
    "critic_improvement": "log10 relative cost the last policy improvement gained: falls and "
                          "stays low (-16: nothing left to gain)",
}


def _charts(prefix, p, n, l, truth, convergence=()):
    """The charts of one run; ``convergence``: the ``convergence/log10_`` tags it logs."""
    charts = {}
    if p * n <= ENTRY_CHARTS_MAX:
        for i in range(p):
            for j in range(n):
                tags = [f"{prefix}C_hat/{i}_{j}"] + (
                    [f"{prefix}C_true/{i}_{j}"] if "C" in truth else [])
                charts[f"{prefix}identifier C[{i},{j}] (C_true: the truth)"] = tags
    else:
        charts[f"{prefix}identifier ||C_hat||_F"] = [f"{prefix}estimates/norm_C_hat"]
    if l <= ENTRY_CHARTS_MAX:
        for i in range(l):
            tags = [f"{prefix}W_hat/{i}"] + ([f"{prefix}W_true/{i}"] if "W" in truth else [])
            charts[f"{prefix}critic W[{i}] (W_true: the truth)"] = tags
    else:
        charts[f"{prefix}critic ||W_hat||"] = [f"{prefix}estimates/norm_W_hat"]
    for i in range(n):
        charts[f"{prefix}tracking x{i}"] = [f"{prefix}signals/x{i}", f"{prefix}signals/xd{i}"]
    for name in convergence:  # one chart each: a line of its own, titled by what it means
        charts[f"{prefix}convergence: {CONVERGENCE_TITLES[name]}"] = [
            f"{prefix}convergence/log10_{name}"]
    if truth:
        for key in ("C", "W"):
            if key in truth:
                charts[f"{prefix}truth: log10 ||{key}_hat - {key}|| / ||{key}||"] = [
                    f"{prefix}truth/log10_relative_error_{key}"]
    if "W" in truth:  # (logged by an experiment that computes its policy's cost: na2014)
        charts[f"{prefix}truth: log10 critic regret (J(W_hat) - J_best) / J_best"] = [
            f"{prefix}truth/log10_critic_regret"]
    charts[f"{prefix}excitation, log10 lambda_min (-30: zero)"] = [
        f"{prefix}excitation/log10_lambda_min_P1", f"{prefix}excitation/log10_lambda_min_P2"]
    return charts


class RunLog:
    """The logging role of a loop: which runs go to the logger, under which tags, and when.

    Parameters
    ----------
    logger : Logger
    log_runs : iterable of int
        The runs logged (those past the batch are left out); tags carry a
        ``run<b>/`` prefix when the batch has more than one run.
    batch_size : int
    truth : dict
        ``{'C': (p, n), 'W': (l,)}`` true values (either may be absent).
    every : int
        Samples between logged samples.
    dt : float

    Besides the signals, the estimates and the excitation, each logged run
    gets the charts that tell without a truth whether learning has converged
    (``convergence/``, log10): the identifier's online error bound
    ``||M1||_F / lambda_min(P1)`` (Remark 3), the relative residual of its
    filtered regression (11), the critic's relative HJB residual (33) and its
    mean over the last :data:`WINDOW_S` seconds (a critic law), the relative
    cost reduction of each policy improvement (-16: none left to make); and
    where a truth is given
    the log10 relative errors of ``C_hat`` and ``W_hat`` (``truth/``).
    """

    def __init__(self, logger, log_runs, batch_size: int, truth: dict, every: int, dt: float):
        from .loggers import NullLogger

        self.logger, self.every, self.dt, self.truth = logger, every, dt, truth
        self.runs = [b for b in log_runs if b < batch_size]
        self.prefixes = {b: (f"run{b}/" if batch_size > 1 else "") for b in self.runs}
        self.active = bool(self.runs) and not isinstance(logger, NullLogger)
        # the critic residuals of the last WINDOW_S seconds of logged samples, per run
        self.windows = {b: collections.deque(maxlen=max(1, round(WINDOW_S / (every * dt))))
                        for b in self.runs}
        self.gains = {}  # run -> log10 of what its last policy improvement gained
        # the truths' tags do not change: formed once, logged at every logged step (as their
        # own tags here, and under the estimates' tags for the logger's run beside this one)
        self.truth_tags, self.truth_beside = {}, {}
        for b in self.runs:
            self.truth_tags.update(_truth_metrics(self.prefixes[b], truth))
            self.truth_beside.update(_truth_metrics(self.prefixes[b], truth, ("C_hat", "W_hat")))

    def start(self, p: int, n: int, l: int, diagnostics=(), improvement: bool = False) -> None:
        """Ask the logger for the charts of the logged runs.

        ``diagnostics``: the names :meth:`OnlineStep.diagnostics
        <torchadp.OnlineStep.diagnostics>` gives; ``improvement``: a policy
        improvement's gains are logged.
        """
        convergence = [t for k in _CONVERGENCE if k in diagnostics for t in _CONVERGENCE[k]]
        convergence += ["critic_improvement"] if improvement else []
        for b in self.runs:
            self.logger.group(_charts(self.prefixes[b], p, n, l, self.truth, convergence))

    def due(self, i: int) -> bool:
        return self.active and i % self.every == 0

    def log(self, steps, x, xd, u, C_hat, W_hat, lam, diagnostics) -> None:
        """Log the due samples of ``steps`` (signals along the first dimension; ``xd`` the run's table).

        ``diagnostics``: :meth:`OnlineStep.diagnostics <torchadp.OnlineStep.diagnostics>` at
        those samples, ``(R, B)`` each.
        """
        due = [(r, i) for r, i in enumerate(steps) if self.due(i)]
        if not due:
            return
        # the due rows of the logged runs, each tensor moved to Python once (a transfer and a
        # conversion per value had cost a third of the paper's loop, profiled)
        rows, runs = index_of([r for r, _ in due], x.device), self.runs
        x, xd = x[rows], xd[index_of([i for _, i in due], x.device)]
        tensors = {"x": x, "xd": xd, "e": x - xd, "u": u[rows], "C_hat": C_hat[rows],
                   "W_hat": W_hat[rows], "ex1": lam["P1"][rows], "ex2": lam["P2"][rows]}
        signals = {name: t[:, runs].tolist() for name, t in tensors.items()}
        named = {k: v[rows][:, runs].tolist() for k, v in diagnostics.items() if k in _CONVERGENCE}
        errors = {key: _relative_errors(tensors[f"{key}_hat"][:, runs], self.truth[key])
                  for key in ("C", "W") if key in self.truth}
        for k, (_, i) in enumerate(due):
            metrics = dict(self.truth_tags)
            for j, b in enumerate(runs):
                prefix, at = self.prefixes[b], {name: v[k][j] for name, v in signals.items()}
                metrics.update(_metrics(prefix, **at))
                metrics.update(_convergence(
                    prefix, {name: v[k][j] for name, v in named.items()}, at["ex1"],
                    self.windows[b], {key: e[k][j] for key, e in errors.items()}))
                if b in self.gains:
                    metrics[f"{prefix}convergence/log10_critic_improvement"] = self.gains[b]
            metrics["time_s"] = i * self.dt  # the step axis in seconds
            self.logger.log_metrics(metrics, step=i)
            if self.truth_beside:  # drawn in its own colour in the estimates' charts
                self.logger.beside("truth").log_metrics(self.truth_beside, step=i)

    def improvement(self, i: int, last: dict, taken) -> None:
        """Log the policy improvement's record ``last`` after sample ``i``."""
        metrics = {}
        for b in self.runs:
            J = last["J_new"][b] if last["taken"][b] else last["J_old"][b]
            if last["ready"][b] and math.isfinite(J):
                metrics[f"{self.prefixes[b]}critic/J_hat"] = J
                # what it gained, relative: it falls to nothing as the policy converges; drawn
                # at every logged sample from here on
                gain = (last["J_old"][b] - J) / last["J_old"][b] if last["J_old"][b] > 0 else 0.0
                self.gains[b] = math.log10(max(gain, GAIN_FLOOR))
            metrics[f"{self.prefixes[b]}critic/improved"] = float(taken[b])
        self.logger.log_metrics(metrics, step=i)
