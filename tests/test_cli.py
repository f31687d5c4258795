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
    from evojax.evaluation import metaworld_client

    for argv in (["--tasks", "press_button", "stack_cups"], ["--tasks", "press_button,stack_cups"]):
        assert eval_cli.parse(argv).tasks == ["press_button", "stack_cups"]
    variants = eval_cli.parse(["--variants", "default,table_color"]).variants
    assert variants == ["default", "table_color"]

    seen = {}
    monkeypatch.setattr(metaworld_client, "client_policy", lambda args: None)
    monkeypatch.setattr(metaworld_client, "MetaWorldTaskEnvs", lambda seed: None)

    def evaluate(policy, tasks, *a, **k):
        seen["tasks"] = tasks
        return {"overall": 0.0, "episodes": 0, "per_difficulty": {}}

    monkeypatch.setattr(metaworld_client, "evaluate", evaluate)
    for tasks in (["reach-v3", "push"], ["reach-v3,push"]):
        metaworld_client.main(["--server", "ws://x", "--tasks", *tasks])
        assert seen["tasks"] == ["reach-v3", "push"]
