"""Study errors name the fix: a required path with its example, the skipped part's reason, the command to run; an
out folder where nothing was computed takes a corrected config."""

import json

from pipelines import rotest_vs_epnp
from pipelines.study import CONFIG_RECORD


def test_the_smoke_config_asks_for_the_models_folder(capsys):
    assert rotest_vs_epnp.main(["run", "smoke", "--out", "unused"]) == 2
    err = capsys.readouterr().err
    assert "smoke_rotest_vs_epnp.yaml: models_dir: required by the controlled part: give models_dir=/path/to/" in err
    assert len(err.strip().splitlines()) == 1


def test_a_misspelt_key_is_named_before_the_missing_one(capsys):
    assert rotest_vs_epnp.main(["run", "smoke", "modles_dir=/x", "--out", "unused"]) == 2
    assert "modles_dir: unknown key (did you mean models_dir?)" in capsys.readouterr().err


def test_a_folder_where_every_part_was_skipped_takes_the_corrected_config(tmp_path, capsys):
    out = tmp_path / "out"
    wrong, right = tmp_path / "typo", tmp_path / "absent_too"
    assert rotest_vs_epnp.main(["run", "smoke", f"models_dir={wrong}", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"no part of {out} has finished: skipped part controlled: no BOP models at {wrong} (give models_dir=" in err
    assert rotest_vs_epnp.main(["run", "smoke", f"models_dir={right}", "--out", str(out)]) == 1
    assert "holds results of another" not in capsys.readouterr().err
    assert json.loads((out / CONFIG_RECORD).read_text())["config"]["models_dir"] == str(right)
    # Nothing finished and nothing run now: aggregate names the command that runs the parts.
    assert rotest_vs_epnp.main(["aggregate", "smoke", f"models_dir={right}", "--out", str(out)]) == 1
    assert f"run `yolopose-study-rotest-vs-epnp run CONFIG --out {out}`" in capsys.readouterr().err
