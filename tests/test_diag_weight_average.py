"""scripts/diag_weight_average.py's averages: what it scores must be the average it names."""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
from diag_weight_average import moving_average, tail_mean  # noqa: E402


def _states():
    return [{"w": torch.tensor([float(i), 2.0 * i]), "n": torch.tensor(i)} for i in range(1, 5)]


def test_tail_mean_is_the_uniform_mean_of_the_last_states():
    s = _states()
    assert torch.allclose(tail_mean(s, 2)["w"], torch.tensor([3.5, 7.0]))
    assert torch.allclose(tail_mean(s, 4)["w"], torch.tensor([2.5, 5.0]))
    assert tail_mean(s, 2)["n"] == 4  # integer buffers are not averaged


def test_moving_average_runs_from_the_first_state():
    s = _states()
    d = 0.5
    want = s[0]["w"].clone()
    for x in s[1:]:
        want = d * want + (1 - d) * x["w"]
    got = moving_average(s, d)
    assert torch.allclose(got["w"], want) and torch.allclose(want, torch.tensor([3.125, 6.25]))
    assert got["n"] == 4 and torch.equal(s[0]["w"], torch.tensor([1.0, 2.0]))  # inputs untouched


def test_moving_average_with_epochs_is_what_training_would_have_kept():
    """With first_epoch the decay warms up as train.ema_decay's does: starting from the
    average train() had after epoch first_epoch, the same updates give the same average."""
    from torch.optim.swa_utils import AveragedModel

    from ntrl_core.train import ema_avg_fn

    states = [{"w": torch.tensor([float(i) ** 2, -float(i)])} for i in range(1, 13)]
    net = torch.nn.Module()
    net.w = torch.nn.Parameter(states[0]["w"].clone())
    ema = AveragedModel(net, avg_fn=ema_avg_fn(0.97))
    for s in states:  # epochs 1..12: epoch 1's update copies, epoch e's follows e - 1 others
        net.w.data.copy_(s["w"])
        ema.update_parameters(net)
    first = 1
    got = moving_average(states, 0.97, first)["w"]
    assert torch.allclose(got, ema.module.w.detach(), atol=1e-6)
    # the warm-up (decays 2/11 ... 12/21) weighs recent states far more than 0.97 throughout
    assert not torch.allclose(got, moving_average(states, 0.97)["w"], atol=1e-2)
