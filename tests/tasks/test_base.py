import pytest
import torch

from rewardgp.tasks.base import Rollouts


def batch(n: int, start: int = 0, paths: bool = True) -> Rollouts:
    ids = torch.arange(start, start + n, dtype=torch.float64)
    return Rollouts(
        contexts=ids[:, None].expand(n, 2).clone(),
        parameters=ids[:, None].expand(n, 3).clone(),
        outcomes=ids[:, None].expand(n, 5).clone(),
        paths=ids[:, None, None].expand(n, 4, 2).clone() if paths else None,
    )


def test_indexing_keeps_rows_together():
    r = batch(6)
    assert len(r) == 6
    for index, rows in [
        (2, [2]),
        (-1, [5]),
        (slice(1, 4), [1, 2, 3]),
        (torch.tensor([4, 0, 4]), [4, 0, 4]),
        ([1, 3], [1, 3]),
        (torch.tensor([True, False, True, False, False, True]), [0, 2, 5]),
    ]:
        sub = r[index]
        assert len(sub) == len(rows)
        for field in (sub.contexts, sub.parameters, sub.outcomes, sub.paths):
            assert field.shape[0] == len(rows)
            assert field.reshape(len(rows), -1)[:, 0].tolist() == [float(i) for i in rows]


def test_cat_and_detach():
    joined = Rollouts.cat([batch(2), batch(3, start=2)])
    assert joined.outcomes[:, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert joined.paths.shape == (5, 4, 2)
    assert Rollouts.cat([batch(2, paths=False), batch(1, paths=False)]).paths is None
    x = torch.ones(1, 3, requires_grad=True)
    grad = Rollouts(torch.zeros(1, 2), x * 2, torch.zeros(1, 5))
    assert grad.parameters.requires_grad and not grad.detach().parameters.requires_grad


def test_bad_rollouts():
    with pytest.raises(ValueError, match="first dimension"):
        Rollouts(torch.zeros(2, 2), torch.zeros(3, 3), torch.zeros(2, 5))
    with pytest.raises(ValueError, match="outcomes must be a 2-d tensor"):
        Rollouts(torch.zeros(2, 2), torch.zeros(2, 3), torch.zeros(2))
    with pytest.raises(ValueError, match="paths"):
        Rollouts(torch.zeros(2, 2), torch.zeros(2, 3), torch.zeros(2, 5), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="paths"):
        Rollouts.cat([batch(1), batch(1, paths=False)])
    with pytest.raises(ValueError, match="at least one"):
        Rollouts.cat([])
    with pytest.raises(IndexError):
        batch(2)[2]
    with pytest.raises(ValueError, match="mask"):
        batch(2)[torch.tensor([True])]
    with pytest.raises(ValueError, match="integers or booleans"):
        batch(2)[torch.tensor([0.5])]
