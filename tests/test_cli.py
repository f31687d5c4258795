"""One convention for lists of names on every command line: space- or comma-separated, or both."""

import pytest

from evojax.cli import name_list


@pytest.mark.parametrize("given", [["a", "b"], ["a,b"], "a,b", ["a, b"], ["a,", "b"], "a b"])
def test_name_list_accepts_spaces_and_commas(given):
    assert name_list(given) == ["a", "b"]


def test_name_list_of_nothing():
    assert name_list(None) == [] and name_list([]) == [] and name_list(",") == []


def test_eval_and_metaworld_take_the_same_task_lists(monkeypatch):
    import eval as eval_cli
    from evojax.evaluation import metaworld_client, metaworld_eval

    for argv in (["--tasks", "press_button", "stack_cups"], ["--tasks", "press_button,stack_cups"]):
        assert eval_cli.parse(argv).tasks == ["press_button", "stack_cups"]
    variants = eval_cli.parse(["--variants", "default,table_color"]).variants
    assert variants == ["default", "table_color"]

    seen = {}

    def evaluate_parallel(url, tasks, *a, **k):
        seen["tasks"] = tasks
        return {"rows": [], "overall": 0.0, "episodes": 0, "per_difficulty": {}}

    monkeypatch.setattr(metaworld_eval, "evaluate_parallel", evaluate_parallel)
    monkeypatch.setattr(metaworld_eval, "format_table", lambda res: "")
    for tasks in (["reach-v3", "push"], ["reach-v3,push"], ["reach-v3, push"], ["reach-v3 push"]):
        metaworld_eval.main(["--server", "ws://x", "--tasks", *tasks, "--out", ""])
        assert seen["tasks"] == ["reach", "push"]
    for argv in ([], ["--tasks", "mt50"], ["--tasks", "all"]):  # one default: MT50
        metaworld_eval.main(["--server", "ws://x", *argv, "--out", ""])
        assert seen["tasks"] == list(metaworld_client.MT50)


def test_one_name_for_actions_executed_per_chunk(monkeypatch, capsys):
    """--execute-steps on eval.py and every benchmark client; the retired names
    (--actions-per-chunk, --horizon) are refused with a message naming it."""
    import eval as eval_cli
    from evojax.evaluation import libero_client, metaworld_eval

    assert eval_cli.parse(["--execute-steps", "4"]).execute_steps == 4
    seen = {}

    def evaluate_parallel(url, tasks, episodes, workers, seed, size, max_steps, steps, *a, **k):
        seen["metaworld"] = steps
        return {"rows": [], "overall": 0.0, "episodes": 0, "per_difficulty": {}}

    monkeypatch.setattr(metaworld_eval, "evaluate_parallel", evaluate_parallel)
    monkeypatch.setattr(metaworld_eval, "format_table", lambda res: "")
    metaworld_eval.main(["--server", "ws://x", "--execute-steps", "5", "--out", ""])
    assert seen["metaworld"] == 5
    monkeypatch.setattr(libero_client, "client_policy", lambda args: None)

    def libero_evaluate(policy, suites, episodes, seed, plus, execute_steps, *a, **k):
        seen["libero"] = execute_steps
        return {}

    monkeypatch.setattr(libero_client, "evaluate", libero_evaluate)
    libero_client.main(["--server", "ws://x", "--execute-steps", "6"])
    assert seen["libero"] == 6
    mains = (eval_cli.parse, metaworld_eval.main, libero_client.main)
    for main in mains:
        for old in ("--actions-per-chunk", "--horizon"):
            with pytest.raises(SystemExit) as e:
                main(["--server", "ws://x", old, "8"] if main is not eval_cli.parse else [old, "8"])
            assert e.value.code == 2
            assert f"{old} was renamed: use --execute-steps" in capsys.readouterr().err
