import pytest

from selfdreamer.common.config import ConfigError, PRESETS, load_config, replace_path, save_config


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_build_and_round_trip_through_yaml(preset, tmp_path):
    cfg = load_config(preset)
    save_config(cfg, tmp_path / "config.yaml")
    assert load_config(file=tmp_path / "config.yaml") == cfg


def test_overrides_are_typed_and_unknown_keys_are_named():
    cfg = load_config("debug", overrides=["train.batch=7", "env.natural_background=true",
                                          "transport.connect=tcp/127.0.0.1:1,tcp/127.0.0.1:2"])
    assert cfg.train.batch == 7 and cfg.env.natural_background is True
    assert cfg.transport.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2")
    with pytest.raises(ConfigError, match="train.bach"):
        load_config("debug", overrides=["train.bach=3"])
    with pytest.raises(ConfigError, match="train.batch"):
        load_config("debug", overrides=["train.batch=three"])
    with pytest.raises(ConfigError, match="agent.algo"):
        load_config("debug", overrides=["agent.algo=ppo"])


def test_config_is_frozen():
    cfg = load_config("debug")
    with pytest.raises(Exception):
        cfg.train.batch = 3
    assert replace_path(cfg, "train.batch", 3).train.batch == 3 and cfg.train.batch == 2


# ---------------------------------------------------------------- the flag table (common/config/cli.py)
def test_every_flag_of_the_table_is_a_real_flag_and_a_real_config_key():
    import inspect

    from selfdreamer.cloud import cli as cloud_cli
    from selfdreamer.common.config import cli
    from selfdreamer.deploy import single
    from selfdreamer.edge import api, cli as edge_cli

    cfg = load_config("debug")
    for table in (cli.CONFIG_FLAGS, cli.EDGE_FLAGS, cli.CLOUD_FLAGS, cli.TRAIN_FLAGS):
        for key in table.values():
            section, name = key.split(".")
            assert hasattr(getattr(cfg, section), name), key
    assert set(cli.EDGE_FLAGS) <= set(vars(edge_cli.parse_args([])))
    assert set(cli.CLOUD_FLAGS) | set(cli.CONFIG_FLAGS) <= set(vars(cloud_cli.parse_args([])))
    assert set(cli.TRAIN_FLAGS) <= set(vars(single.build_parser().parse_args(["--logdir", "x"])))
    keywords = set(inspect.signature(api.Edge).parameters)
    assert set(cli.EDGE_FLAGS) - {"deadline"} <= keywords      # the Python API's keywords are the CLI's flags


def test_flag_values_reads_a_namespace_or_keywords_and_leaves_out_what_was_not_given():
    import argparse

    from selfdreamer.common.config.cli import EDGE_FLAGS, flag_values
    args = argparse.Namespace(task="reacher_easy", mask_period=None, seed="auto", server="tcp/h:1")
    assert flag_values(args, EDGE_FLAGS, seed=None) == {"env.task": "reacher_easy", "edge.server": "tcp/h:1"}
    assert flag_values({"task": "cup_catch", "episodes": 0}, EDGE_FLAGS) == {"env.task": "cup_catch",
                                                                           "edge.episodes": 0}
    assert flag_values({}, EDGE_FLAGS, seed=3) == {"train.seed": 3}


def test_the_edge_cli_and_the_python_api_build_the_same_config(tmp_path):
    from selfdreamer.edge import cli as edge_cli
    argv = ["--task", "reacher_easy", "--mask-period", "3", "--edge-id", "e-1", "--server", "tcp/10.0.0.1:7447",
            "--episodes", "2", "--outbox", str(tmp_path), "--seed", "5", "--run-id", "r1", "--preset", "debug"]
    from_cli = edge_cli.build_config(edge_cli.parse_args(argv))
    from_api = load_config("debug", values={"env.task": "reacher_easy", "env.mask_period": 3, "edge.edge_id": "e-1",
                                            "edge.server": "tcp/10.0.0.1:7447", "edge.episodes": 2,
                                            "edge.outbox": str(tmp_path), "train.seed": 5,
                                            "transport.run_id": "r1"})
    assert from_cli == from_api


def test_config_error_has_its_own_module_and_the_config_modules_import_in_one_direction():
    import ast
    import pathlib

    from selfdreamer.common.config import errors
    assert errors.ConfigError is ConfigError
    folder = pathlib.Path(errors.__file__).parent
    graph = {}
    for path in folder.glob("*.py"):
        tree = ast.parse(path.read_text())
        graph[path.stem] = {n.module.split(".")[0] for n in ast.walk(tree)
                            if isinstance(n, ast.ImportFrom) and n.level == 1 and n.module}
    assert graph["errors"] == set()

    def reaches(start, goal, seen=()):
        return any(m == goal or (m not in seen and reaches(m, goal, (*seen, m))) for m in graph.get(start, ()))
    cycles = sorted(m for m in graph if reaches(m, m))
    assert not cycles, f"import cycles among common/config modules: {cycles}"
