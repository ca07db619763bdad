"""The policy improvement on the real plant's controller: searches off the deadline, weights swapped between samples."""

import threading

import numpy as np
import pytest
import torch

import torchadp as ta
from experiments.hil import rk4
from models import na2014
from problems import paper_setup
from torchadp.improvement import ModelPolicyImprovement, PolicyImprovement

DT = 1e-3
ONES = torch.ones(1, 3)
EVERY = 0.01  # an improvement due every ten samples


class Halving(PolicyImprovement):
    """Proposes ``W / 2`` with the cost ``|W|^2``: always lower, so always taken."""

    def __init__(self, **when):
        super().__init__(every=EVERY, gate=None, **when)

    def objective(self, controller, W, t, reference, scale, runs):
        return (W * W).sum(-1)

    def propose(self, controller, W, t, reference, scale, runs):
        return W / 2, self.objective(controller, W / 2, t, reference, scale, runs), \
            self.objective(controller, W, t, reference, scale, runs), torch.ones(len(runs),
                                                                                  dtype=torch.bool)


class Raising(Halving):
    def propose(self, *args):
        raise RuntimeError("the search broke")


class Blocked(Halving):
    """Waits for ``release`` before it proposes: a search as slow as the test wants."""

    release = threading.Event()

    def propose(self, *args):
        assert self.release.wait(30)
        return super().propose(*args)


def controller(improvement, **options):
    ctrl, id_law, _ = paper_setup(gamma2=None)
    return ta.SampledController(ctrl, id_law, None, DT, na2014.reference,
                                policy_improvement=improvement, **options)


def drive(sc, samples, x=None, start=0, wait=True):
    """``samples`` calls on the paper's plant, housekeeping after each; ``wait``: each search
    waited for before the next sample (so when it lands does not depend on the machine)."""
    x = np.array([0.5, -0.3]) if x is None else x
    for i in range(start, start + samples):
        u = sc(i * DT, x)
        sc.housekeeping()
        if wait:  # a search submitted by that housekeeping: its result taken before the next
            sc.wait_for_search(120)
        x = rk4(x, float(u[0, 0]), DT)
    return x


@pytest.mark.parametrize("improve_in", ["thread", "process"])
def test_each_due_search_halves_the_weights_between_two_samples(improve_in):
    sc = controller(Halving(), improve_in=improve_in)
    drive(sc, 10)  # samples 0-9: the first search is due after sample 10
    assert torch.equal(sc.W_hat, ONES)
    drive(sc, 1, start=10)  # due, submitted, waited for, swapped before sample 11
    assert torch.equal(sc.W_hat, ONES / 2)
    drive(sc, 20, start=11)  # due at 20 and 30
    assert torch.equal(sc.W_hat, ONES / 8)
    history = sc.improvement.history
    assert [h["t"] for h in history] == pytest.approx([0.01, 0.02, 0.03])
    assert [h["J_new"][0] for h in history] == pytest.approx([0.75, 0.1875, 0.75 / 16])
    assert sc.counts["improvement"] == 3
    sc.close()


def test_the_next_sample_runs_on_the_swapped_weights():
    """The control after a swap is the one a controller holding those weights from the start
    gives (the critic's feedback reads W_hat; nothing else of the state moved)."""
    sc = controller(Halving(), improve_in="thread")
    x = drive(sc, 11)
    same = controller(None)
    drive(same, 11)
    with torch.no_grad():
        same.sync()
        same.controller.critic.W_hat.fill_(0.5)
        same._pack()
    assert torch.equal(sc(11 * DT, x), same(11 * DT, x))
    sc.close()


@pytest.mark.parametrize("improve_in", ["thread", "process"])
def test_a_search_that_raises_is_reported_and_takes_no_weights(improve_in):
    seen = []
    sc = controller(Raising(), on_report=seen.append, improve_in=improve_in)
    drive(sc, 25)
    assert torch.equal(sc.W_hat, ONES)
    assert sc.counts["improvement"] == 2 and "raised RuntimeError: the search broke" in seen[0].text
    sc.close()


def test_a_slow_search_delays_no_sample_and_a_late_one_takes_no_weights():
    Blocked.release.clear()
    sc = controller(Blocked(), improve_timeout=0.02, improve_in="thread")  # (its event here)
    drive(sc, 40, wait=False)  # the search from sample 10 is blocked: the samples go on
    assert sc.searching and sc.index == 39
    Blocked.release.set()
    assert sc.wait_for_search(30)  # taken at sample 39: 29 samples after its snapshot
    assert torch.equal(sc.W_hat, ONES)
    assert "more than improve_timeout" in sc.reports[-1].text
    sc.close()


def test_a_checkpoint_taken_while_a_search_is_under_way_drops_it_and_resumes():
    Blocked.release.clear()
    sc = controller(Blocked(), improve_in="thread")
    x = drive(sc, 5)
    x = drive(sc, 10, x, start=5, wait=False)  # the search from sample 10 under way
    assert sc.searching
    state = sc.state_dict()
    assert torch.equal(state["controller"]["critic.W_hat"], ONES)
    restored = controller(Blocked(), carry_over=True, improve_in="thread")
    restored.load_state_dict(state)
    assert not restored.searching
    Blocked.release.set()
    sc.close()
    # the dropped search is not taken; the restored controller searches again when next due
    drive(restored, 10, x, start=15)
    assert torch.equal(restored.W_hat, ONES / 2)
    assert [h["t"] for h in restored.improvement.history] == pytest.approx([0.02])
    restored.close()


def test_a_gated_improvement_needs_the_pee_identifier_law():
    ctrl, _, _ = paper_setup(gamma2=None)
    law = ta.optim.NormalisedGradient([ctrl.identifier.C_hat], gain=1.0)
    with pytest.raises(ValueError, match="ParameterEstimationError"):
        ta.SampledController(ctrl, law, None, DT, na2014.reference,
                             policy_improvement=ModelPolicyImprovement())
    with pytest.raises(ValueError, match="improve_in"):
        controller(Halving(), improve_in="fiber")


def test_on_the_paper_plant_the_improved_policy_is_near_the_best_in_its_basis():
    """The experiment's improvement (compile off: autograd), searches waited for: its regret
    against the best policy in the basis as the simulated loop's (0.0196 there, both
    improvements taken by 4 s)."""
    sc = controller(ModelPolicyImprovement(compile=False))
    drive(sc, 4500)
    taken = [h["t"] for h in sc.improvement.history if any(h["taken"])]
    assert taken
    regret = (na2014.policy_cost(sc.W_hat.double())[0] - na2014.J_BEST) / na2014.J_BEST
    assert float(regret) < 0.03
    sc.close()
