"""``pbd bench WHAT --OPTION VALUE``: options are the benchmark function's keywords, typed by their defaults."""

import pytest

from pbd import bench


def fake(scenes: int = 3, seed: int = 0, mode: str = "a", scale: float = 1.0, full: bool = False) -> dict:
    return {"scenes": scenes, "seed": seed, "mode": mode, "scale": scale, "full": full}


def test_options_take_the_type_of_the_keywords_default():
    got = fake(**bench._options(fake, {"scenes": "30", "seed": "7", "mode": "b", "scale": "0.5", "full": "yes"}))
    assert got == {"scenes": 30, "seed": 7, "mode": "b", "scale": 0.5, "full": True}


def test_an_unknown_or_badly_typed_option_is_a_clear_error():
    with pytest.raises(ValueError, match=r"unknown option --frames \(this benchmark takes: --scenes --seed"):
        bench._options(fake, {"frames": "3"})
    with pytest.raises(ValueError, match=r"--scenes: expected int, got 'many'"):
        bench._options(fake, {"scenes": "many"})
    with pytest.raises(ValueError, match=r"--full: expected bool"):
        bench._options(fake, {"full": "perhaps"})


def test_every_registered_benchmark_resolves_to_a_function():
    from pbd.contract import benches, import_node_packages

    import_node_packages()
    assert {"sim", "camera", "recorder", "hole", "track", "plan", "replan", "fusion", "teach"} <= set(benches())
    for name in benches():
        assert callable(bench.resolve(name)), name
    with pytest.raises(ValueError, match="no benchmark 'nope'"):
        bench.resolve("nope")


def test_cli_passes_options_and_refuses_junk(capsys):
    from pbd import cli

    with pytest.raises(SystemExit) as e:
        cli.main(["bench", "sim", "--no-such", "1"])
    assert e.value.code == 2
    assert "unknown option --no-such" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main(["bench", "sim", "--seed"])
    assert e.value.code == 2
    assert "--seed needs a value" in capsys.readouterr().err
