import io
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _toy import ToyTask, run_toy

from rewardgp.active import ActiveConfig
from rewardgp.raters.asker import ask
from rewardgp.raters.human import RaterClosed
from rewardgp.raters.store import RatingStore
from rewardgp.raters.terminal import TerminalRater
from rewardgp.tasks.base import Rollouts

ROOT = Path(__file__).resolve().parents[2]


def one_rollout():
    return Rollouts(
        contexts=torch.zeros(1, 1, dtype=torch.float64),
        parameters=torch.zeros(1, 3, dtype=torch.float64),
        outcomes=torch.tensor([[0.25, -0.5, 1.0]], dtype=torch.float64),
    )


def scripted(answers):
    answers = list(answers)
    prompts = []

    def read_line(prompt):
        prompts.append(prompt)
        if not answers:
            raise EOFError
        return answers.pop(0)

    return read_line, prompts


def test_reasks_until_the_answer_is_a_number_on_the_scale():
    read_line, prompts = scripted(["abc", "11", "nan", "", "<b>7</b>", "7.5"])
    out = io.StringIO()
    rater = TerminalRater(scale=(0, 10), outcome_names=("a", "b", "c"), read_line=read_line, output=out)
    assert rater.rate(one_rollout()).tolist() == [7.5]
    assert prompts == ["Rating 0 .. 10 (s to skip): "] * 6
    text = out.getvalue()
    assert text.count("please answer again") == 5
    assert "got 'abc'" in text and "got 11" in text and "got 'nan'" in text
    assert "a = 0.25" in text and "c = 1" in text


def test_skip_and_end_of_input():
    read_line, _ = scripted(["s", " SKIP "])
    rater = TerminalRater(read_line=read_line, output=io.StringIO())
    assert all(math.isnan(v) for v in rater.rate(Rollouts.cat([one_rollout(), one_rollout()])).tolist())
    with pytest.raises(RaterClosed, match="resume the run with resume=true"):
        rater.rate(one_rollout())


def test_whole_marks_only_with_a_step():
    read_line, _ = scripted(["6.5", "6"])
    out = io.StringIO()
    rater = TerminalRater(scale=__import__("rewardgp.raters.human", fromlist=["RatingScale"]).RatingScale(0, 10, 1),
                          read_line=read_line, output=out)  # fmt: skip
    assert rater.rate(one_rollout()).tolist() == [6.0]
    assert "in steps of 1" in out.getvalue()


def test_the_animation_is_written_and_recorded(tmp_path):
    calls = []

    def render(rollouts, index, *, every):
        calls.append(every)
        return np.full((2, 4, 6, 3), 200, dtype=np.uint8)

    with RatingStore(tmp_path / "r.sqlite") as store:
        store.record_rollouts(one_rollout(), rollout_ids=[5], iteration=0)
        read_line, _ = scripted(["3"])
        out = io.StringIO()
        rater = TerminalRater(render=render, render_dir=tmp_path / "renders", read_line=read_line, output=out)
        assert ask(store, rater, one_rollout(), rollout_ids=[5], iteration=0, kind="initial").tolist() == [3.0]
        file = tmp_path / "renders" / "rollout_5.gif"
        assert file.read_bytes()[:6] == b"GIF89a" and f"animation: {file}" in out.getvalue()
        assert store.rendering(5) == (file, "image/gif") and calls == [2]
    with pytest.raises(ValueError, match="render_dir must be given"):
        TerminalRater(render=render)


def test_a_run_rated_at_the_terminal(tmp_path):
    task = ToyTask()
    typed = iter(["5", "oops", "3", "s", "8", "2", "9", "1", "4", "6", "7"] * 5)
    accepted = []

    def read_line(prompt):
        text = next(typed)
        if text != "oops":
            accepted.append(math.nan if text == "s" else float(text))
        return text

    cfg = ActiveConfig(rollouts_per_iteration=10, eval_rollouts=10, threshold=0.3, max_queries_per_iteration=2)
    out = io.StringIO()
    summary = run_toy(
        task,
        TerminalRater(read_line=read_line, output=out),
        cfg,
        seed=0,
        iterations=3,
        run_dir=tmp_path,
        oracle=False,
        progress=False,
        plot_every=0,
    )
    with RatingStore(tmp_path / "ratings.sqlite") as store:
        stored = [r.value for r in store.ratings()]
        assert {r.rater for r in store.ratings()} == {"terminal"}
    assert np.array_equal(np.array(stored), np.array(accepted), equal_nan=True)
    assert summary["queries"] == len(accepted) >= 3 and summary["ratings"] == sum(not math.isnan(v) for v in accepted)
    assert "Question 1 of" not in out.getvalue()  # nothing is known before the first iteration ends
    assert "Question 1 (at most 8)" in out.getvalue()


@pytest.mark.skipif(sys.platform != "linux", reason="uses a pseudo-terminal")
def test_the_trainer_asks_at_a_real_terminal(tmp_path):
    """``python -m trainers.active_reward rater=terminal`` in a pseudo-terminal, answered by typing."""
    pexpect = pytest.importorskip("pexpect")
    args = [
        "-m",
        "trainers.active_reward",
        "rater=terminal",
        "iterations=1",
        "rollouts_per_iteration=2",
        "initial_ratings=2",
        "max_queries_per_iteration=0",
        "eval_rollouts=2",
        "oracle=false",
        "plot_every=0",
        f"run_dir={tmp_path}",
    ]
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    child = pexpect.spawn(sys.executable, args, cwd=ROOT, env=env, encoding="utf-8", timeout=120)
    try:
        for answer in ("seven", "7", "11", "3"):
            child.expect(r"Rating 0 \.\. 10 \(s to skip\): ")
            child.sendline(answer)
        child.expect("ratings asked: 2")
        child.expect(pexpect.EOF)
    finally:
        child.close()
    assert child.exitstatus == 0, child.before
    with RatingStore(tmp_path / "ratings.sqlite") as store:
        assert [r.value for r in store.ratings()] == [7.0, 3.0]
        assert all(store.rendering(r.rollout_id)[0].exists() for r in store.ratings())


def test_a_comparison_at_the_terminal_shows_both_and_reasks_until_a_key(tmp_path):
    from rewardgp.raters.asker import ask_comparisons

    calls = []

    def render(rollouts, index, *, every):
        calls.append(float(rollouts.outcomes[index, 0]))
        return np.full((2, 4, 6, 3), 100, dtype=np.uint8)

    left, right = one_rollout(), one_rollout()
    right = Rollouts(right.contexts, right.parameters, right.outcomes * 2)
    pair = Rollouts.cat([left, right])
    with RatingStore(tmp_path / "r.sqlite") as store:
        store.record_rollouts(pair, rollout_ids=[4, 7], iteration=0)
        read_line, prompts = scripted(["3", "left or right", "7", " = ", "2", "S", "LEFT"])
        out = io.StringIO()
        rater = TerminalRater(
            outcome_names=("a", "b", "c"),
            render=render,
            render_dir=tmp_path / "renders",
            read_line=read_line,
            output=out,
        )
        got = ask_comparisons(
            store, rater, pair[[0, 1]], pair[[1, 0]], first_ids=[4, 7], second_ids=[7, 4], iteration=0, kind="query"
        )
        assert [c.answer for c in got] == [0.0, -1.0]  # "3", the phrase and "7" refused, then "=", then "2"
        assert prompts == ["1 left better, 2 right better, = about equal (s to skip): "] * 5
        text = out.getvalue()
        assert text.count("please answer again") == 3 and "got '3'" in text
        assert "rollout 4 (left) or rollout 7 (right)" in text and "rollout 7 (left) or rollout 4 (right)" in text
        assert "a = 0.25" in text and "a = 0.5" in text  # both rollouts' features
        for rid in (4, 7):
            assert f"animation: {tmp_path / 'renders' / f'rollout_{rid}.gif'}" in text
        assert calls == [0.25, 0.5]  # each rendered once, then read back from the store
        assert [c.answer for c in store.comparisons()] == [0.0, -1.0] and store.comparisons()[0].rater == "terminal"
    # alone (no store): a skip, a word, then the end of input
    assert math.isnan(rater.compare(left, right).item()) and rater.compare(left, right).tolist() == [1.0]
    with pytest.raises(RaterClosed, match="every answer so far is in the store"):
        rater.compare(left, right)
