"""Extension points as a stranger uses them: a network registered by a module of one's own (`--import`), trained
and served by the real commands; training recipes as files (`--recipe`), and the shipped models' recipes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from prediction_server.recipe import check_recipe, read_recipe
from protocol import Client, encode_image
from tests.test_train import toy_dataset

ROOT = Path(__file__).resolve().parents[1]

# a user's module, as they would write it: it knows only the documented contract (docs/networks.md)
PLUGIN = """
from torch import nn

from prediction_server.networks import register_network


class TinyNet(nn.Module):
    def __init__(self, channels, height, width, outputs, hidden=8):
        super().__init__()
        self.body = nn.Sequential(nn.AvgPool2d(6), nn.Flatten(), nn.Linear(channels * (height // 6) * (width // 6),
                                  hidden), nn.ReLU(), nn.Linear(hidden, outputs))

    def forward(self, x):
        return self.body(x)


register_network("tiny_net", TinyNet, preprocessing="rgb", defaults={"hidden": 8})
"""


def prediction_server(*argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "prediction_server.cli", *argv], capture_output=True, text=True,
                          cwd=cwd, timeout=100)  # fmt: skip


@pytest.fixture(scope="module")
def plugin(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("plugin")
    (root / "my_networks.py").write_text(PLUGIN)
    toy_dataset(root / "train", 12, seed=1)
    return root


def test_a_network_of_ones_own_trains_and_serves_through_import(plugin: Path) -> None:
    model = plugin / "tiny.safetensors"
    done = prediction_server("train", "--import", "my_networks", "--network", "tiny_net", "--data", "train",
                             "--epochs", "2", "--quiet", "--out", str(model), cwd=plugin)  # fmt: skip
    assert done.returncode == 0, done.stderr
    meta = json.loads(done.stdout.strip().splitlines()[-1])
    assert len(meta["version"]) == 12

    # without the import, the model file names a network this process does not know: a clear model error
    refused = prediction_server("serve", "--model", str(model), cwd=plugin)
    assert refused.returncode == 1
    assert "'tiny_net'" in refused.stderr and "--import my_networks" in refused.stderr  # the file names its module

    server = subprocess.Popen([sys.executable, "-m", "prediction_server.cli", "serve", "--model", str(model),
                               "--import", "my_networks", "--port", "0"], cwd=plugin, stdout=subprocess.PIPE,
                              text=True)  # fmt: skip
    try:
        assert server.stdout is not None
        host, port = server.stdout.readline().split()[-1].rsplit(":", 1)
        with Client(host, int(port), name="stranger") as client:
            frame = np.zeros((90, 120, 3), np.uint8)
            frame[:, 70:] = 220  # the toy data's "turn right"
            reply = client.request("predict", image=encode_image(frame))
        assert reply["model"]["version"] == meta["version"] and len(reply["probs"]) == 3
    finally:
        server.terminate()
        server.wait(timeout=10)


def test_an_import_that_fails_is_one_clear_line(plugin: Path) -> None:
    done = prediction_server("train", "--import", "no_such_module", "--data", "train", "--out", "x.safetensors",
                             cwd=plugin)  # fmt: skip
    assert done.returncode == 1 and "--import no_such_module: ModuleNotFoundError" in done.stderr


def test_a_recipe_sets_the_knobs_and_the_command_line_overrides_it(plugin: Path) -> None:
    recipe = plugin / "recipe.toml"
    recipe.write_text('[train]\nepochs = 1\nlr = 0.002\noptimizer = "sgd"\nmomentum = 0.5\nval_split = 0.25\n')
    model = plugin / "recipe.safetensors"
    done = prediction_server("train", "--recipe", str(recipe), "--lr", "0.003", "--network", "small_cnn", "--data",
                             "train", "--quiet", "--out", str(model), cwd=plugin)  # fmt: skip
    assert done.returncode == 0, done.stderr
    from prediction_server.modelfile import load_model

    config = load_model(str(model))[1].training["config"]
    assert (config["epochs"], config["lr"], config["optimizer"], config["momentum"], config["val_split"]) == (
        1, 0.003, "sgd", 0.5, 0.25)  # fmt: skip

    # a frame network refuses a field only the recurrent trainer reads, by the schema
    recipe.write_text("[train]\nepochs = 1\nunseen_weight = 5\n")
    refused = prediction_server("train", "--recipe", str(recipe), "--data", "train", "--out", str(model), cwd=plugin)
    assert refused.returncode == 1 and "unseen_weight" in refused.stderr and "no memory" in refused.stderr


def test_an_old_option_still_works_and_says_where_it_went(plugin: Path) -> None:
    done = prediction_server("train", "--optimizer", "sgd", "--epochs", "1", "--network", "small_cnn", "--data",
                             "train", "--quiet", "--out", str(plugin / "old.safetensors"), cwd=plugin)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "--optimizer is deprecated" in done.stderr and "optimizer = 'sgd'" in done.stderr


def test_a_bad_recipe_names_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no recipe field 'learning_rate'"):
        check_recipe({"learning_rate": 1.0})
    with pytest.raises(ValueError, match="epochs = 'ten' should be int"):
        check_recipe({"epochs": "ten"})
    with pytest.raises(ValueError, match="given on the command line"):
        check_recipe({"data": ["x"]})
    assert check_recipe({"lr": 1}) == {"lr": 1.0}  # TOML's 1 is a float field's 1.0
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\n")
    with pytest.raises(ValueError, match="is not TOML"):
        read_recipe(str(bad))
    bad.write_text("[other]\nepochs = 1\n")
    with pytest.raises(ValueError, match="one \\[train\\] table"):
        read_recipe(str(bad))


@pytest.mark.parametrize("task", ["reach_flag", "follow_line", "reach_correct_object", "eat_disks"])
def test_each_shipped_models_recipe_is_the_one_it_was_trained_with(task: str) -> None:
    from prediction_server.modelfile import read_model_file

    recipe = read_recipe(str(ROOT / "recipes" / f"{task}.toml"))
    config = read_model_file(ROOT / "models" / f"{task}.safetensors").spec.training["config"]
    assert recipe and {key: config.get(key) for key in recipe} == recipe
