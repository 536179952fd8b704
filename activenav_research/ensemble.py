"""`activenav-research ensemble`: one model of several recurrent models trained on one frozen encoder, acting by
their average policy.

`ensemble_models` reads two or more model files of one recurrent network (`rgb_gru`, `rgb_gru_act`,
`rgb_gru_track`, ... with their memory) whose frozen encoder is the same, bit for bit, as `train --init
MODEL --encoder-only` leaves it, and writes one file of the network `NAME_ensemble`
(`activenav_research.networks`, served with `--import activenav_research.networks`) with `heads` = all their
members: the encoder once, each model's memory (and tracker) as a member, its weights unchanged. The result acts by the
members' average policy (log of the mean of their softmaxes) and, where the network reads the previous action,
feeds every member the one action taken: the argmax of that average. Each member alone is what its own file
was; together they are a deep ensemble, whose frame errors are not the same frames'. Nothing is trained.
"""

from __future__ import annotations

import os
from typing import Any

import torch

from activenav_research.networks import ENSEMBLES
from prediction_server.modelfile import ModelSpec, load_model, save_model
from prediction_server.networks import NETWORKS, RecurrentNet
from prediction_server.train_recurrent import frozen_keys
from protocol.cli import command_line


def base_of(name: str) -> str:
    """The network whose members an ensemble network `name` holds (`name` itself for a one-member network)."""
    return getattr(NETWORKS[name].build, "base", name) if name in NETWORKS else name


def _members(module: RecurrentNet) -> list[dict[str, torch.Tensor]]:
    """Each member's weights by the names a one-member network gives them (`project.*`, `gru.*`, ...)."""
    state = {k: v for k, v in module.state_dict().items() if not k.startswith(frozen_keys(module))}
    if module.heads == 1:
        return [state]
    return [{k.split(".", 2)[2]: v for k, v in state.items() if k.startswith(f"members.{i}.")}
            for i in range(module.heads)]  # fmt: skip


def ensemble_models(paths: list[str], out: str, dtype: str = "float32") -> dict[str, Any]:
    """Write to `out` the ensemble of the models at `paths` (the module docstring); returns its version, network,
    members and size. A `ValueError` names what does not fit: fewer than two files, a network without members
    (a frame network, one without a memory, `rgb_gru_fc` or `rgb_gru_track_fc`, whose encoder learnt), networks
    of different kinds, hyperparameters other than `heads`, frames, actions or worlds that differ, or encoders
    that are not equal."""
    if len(paths) < 2:
        raise ValueError(f"an ensemble is of two or more models, got {len(paths)}")
    loaded = [load_model(p) for p in paths]
    first_module, first, _ = loaded[0]
    name = base_of(first.network)
    if name not in ENSEMBLES or not isinstance(first_module, RecurrentNet):
        raise ValueError(f"{paths[0]} is a {first.network}: an ensemble is made of recurrent networks whose "
                         f"members share one frozen encoder; these are {sorted(ENSEMBLES)}")  # fmt: skip
    defaults = NETWORKS[name].defaults  # a hyperparameter given as its default is the same network

    def shape_of(spec: ModelSpec) -> dict[str, Any]:
        return {k: v for k, v in {**defaults, **spec.hyperparameters}.items() if k != "heads"}

    shape = shape_of(first)
    encoder = {k: v for k, v in first_module.state_dict().items() if k.startswith(frozen_keys(first_module))}
    members: list[dict[str, torch.Tensor]] = []
    for path, (module, spec, _) in zip(paths, loaded, strict=True):
        mine = shape_of(spec)
        if base_of(spec.network) != name or mine != shape:
            raise ValueError(f"{path} is a {spec.network} {mine}, {paths[0]} a {name} {shape}: one network only")
        if tuple(spec.input_shape) != tuple(first.input_shape) or spec.action_names != first.action_names:
            raise ValueError(f"{path} takes frames {spec.input_shape} and acts {spec.action_names}; {paths[0]} "
                             f"{first.input_shape} and {first.action_names}")  # fmt: skip
        if spec.world != first.world:
            raise ValueError(f"{path} was trained on world {spec.world}, {paths[0]} on {first.world}")
        theirs = {k: v for k, v in module.state_dict().items() if k.startswith(frozen_keys(module))}
        if theirs.keys() != encoder.keys() or any(not torch.equal(theirs[k], encoder[k]) for k in encoder):
            raise ValueError(f"{path}'s frozen encoder is not {paths[0]}'s: members must be trained on one "
                             "encoder (train --init THE_SAME_MODEL --encoder-only)")  # fmt: skip
        members.extend(_members(module))  # type: ignore[arg-type]
    training = {
        "command": command_line(),
        "ensemble": [
            {
                "model": os.path.basename(p),
                "version": v,
                "heads": m.heads,
                "command": s.training.get("command"),
                "best_epoch": s.training.get("best_epoch"),
                "val_error": s.training.get("val_error"),
                "test_error": s.training.get("test_error"),
            }
            for p, (m, s, v) in zip(paths, loaded, strict=True)
        ],
    }
    hyperparameters = {k: v for k, v in first.hyperparameters.items() if k != "heads"}
    spec = ModelSpec(ENSEMBLES[name], {**hyperparameters, "heads": len(members)}, first.input_shape,
                     first.action_names, training, first.world)  # fmt: skip
    result = spec.build()
    weights = dict(encoder)
    for i, member in enumerate(members):
        weights.update({f"members.{i}.{k}": v for k, v in member.items()})
    result.load_state_dict(weights)  # strict: every weight of the ensemble is one of its members'
    version = save_model(out, result, spec, dtype)
    return {"model": out, "version": version, "network": ENSEMBLES[name], "heads": len(members),
            "members": [m["version"] for m in training["ensemble"]], "bytes": os.path.getsize(out)}  # fmt: skip
