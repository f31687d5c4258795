"""The suite's own setup (tests/conftest.py): the tests its `slow` marks and `--dist loadfile` work
units name exist, each test's work unit, and the XLA flags of the session and of `default_xla`
tests."""

import ast
import os

import conftest
import pytest


def _tests_in(filename: str) -> set[str]:
    with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), filename)) as f:
        tree = ast.parse(f.read())
    return {
        n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")
    }


def test_the_named_tests_exist():
    for table in (conftest.SLOW_TESTS, conftest.SPLIT_FILES):
        for filename, names in table.items():
            missing = set(names) - _tests_in(filename)
            assert not missing, (filename, missing)


def test_work_units_split_only_the_named_tests():
    mp = "tests/test_multiprocess.py"
    unit = conftest.work_unit
    assert unit(f"{mp}::test_two_process_eval_reports_the_one_process_successes") == f"{mp}::split"
    assert (
        unit(f"{mp}::test_inconsistent_launcher_variables_fail_before_connecting[env0-JAX]")
        == f"{mp}::split"
    )
    assert unit(f"{mp}::test_two_processes_train_as_one") == mp  # with the module's fixtures
    assert unit("tests/test_training.py::test_optimizer_recipe") == "tests/test_training.py"
    assert unit("tests/test_eval.py::test_x") == "tests/test_eval.py"


def _fast_flags_set() -> set[str]:
    return {f for f in conftest.FAST_COMPILE_XLA_FLAGS if f in os.environ["XLA_FLAGS"].split()}


def test_the_session_compiles_with_the_fast_flags_unless_asked_not_to():
    want = (
        set()
        if os.environ.get(conftest.DEFAULT_XLA_ENV) == "1"
        else set(conftest.FAST_COMPILE_XLA_FLAGS)
    )
    assert _fast_flags_set() == want


@pytest.mark.default_xla
def test_a_default_xla_test_runs_without_the_fast_flags():
    assert os.environ.get(conftest.DEFAULT_XLA_ENV) == "1"
    assert _fast_flags_set() == set()
    assert "--xla_force_host_platform_device_count=8" in os.environ["XLA_FLAGS"]


def test_xla_flags_are_added_by_name_and_removed_by_name(monkeypatch):
    from evojax.xla_flags import add_xla_flags, without_flags

    monkeypatch.setenv("XLA_FLAGS", "--xla_a=1 --xla_b")
    add_xla_flags("--xla_a=2", "--xla_c=3")  # --xla_a is set already: the environment's value wins
    assert os.environ["XLA_FLAGS"] == "--xla_a=1 --xla_b --xla_c=3"
    assert without_flags(os.environ["XLA_FLAGS"], ["--xla_a", "--xla_c"]) == "--xla_b"
