"""The suite's own setup (tests/conftest.py): the tests its `slow` marks and `--dist loadfile` work
units name exist, and each test's work unit."""

import ast
import os

import conftest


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
