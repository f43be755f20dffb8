"""Command lines generated from the config dataclasses (common/config.py), so a flag is declared once: its name is
the field's (`--total-steps` for TrainConfig.total_steps), its type the default's, its help the field's docstring.

    p = parser("python -m learner.learner", __doc__)
    add_run_arguments(p, train=("total_steps", "logdir", ...), bus=("endpoint", "run"))
    rc = run_config(p.parse_args(argv))   # --run-config FILE first, then the flags given on top of it

A flag left out keeps the value of the `--run-config` file (or the dataclass default without one); `--piles`
sets TrainConfig.n_piles and piles_draw together; `--set`, `--epochs` and `--mini-batch` add overrides of
PolicyConfig / PPOConfig and the MDP's EnvConfig switches (RunConfig.overrides); a training entry point's
`--preset` (common.config.PRESETS) comes first, so those flags win over it.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import textwrap

from common.config import (PRESETS, REGIMES, ActorConfig, BusConfig, RunConfig, TrainConfig, parse_overrides,
                           piles_arg, preset_settings)

SECTIONS = {"train": TrainConfig, "bus": BusConfig, "actor": ActorConfig}
CHOICES = {"env": ("E1", "E2", "E3", "E4"), "feasibility": ("tfm", "kinematic"), "regime": tuple(REGIMES)}
"""Fields whose flags take one of these values."""


def parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """A parser whose description is the first paragraph of `doc` (a module docstring) and whose epilog is the
    rest, kept as written (usage examples)."""
    head, _, rest = doc.partition("\n\n")
    return argparse.ArgumentParser(prog=prog, description=head, epilog=rest,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)


@functools.cache
def field_docs(cls) -> dict[str, str]:
    """Field name → the first sentence of the docstring written under it in the class body."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    out = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            text = " ".join(str(nxt.value.value).split())
            out[node.target.id] = text.split(". ")[0].rstrip(".")
    return out


def add_fields(p: argparse.ArgumentParser, section: str, names, flags: dict[str, str] | None = None,
               defaults: dict | None = None) -> None:
    """One flag per field of SECTIONS[section] in `names` (`flags` renames some). Defaults stay unset in the
    namespace (dest "<section>.<field>") so that `run_config` knows what was given, except those of `defaults`
    (an entry point's own default for a field)."""
    cls = SECTIONS[section]
    docs, own = field_docs(cls), defaults or {}
    for name in names:
        default = own.get(name, getattr(cls(), name))
        flag = (flags or {}).get(name, "--" + name.replace("_", "-"))
        kw: dict = {"dest": f"{section}.{name}", "default": own[name] if name in own else argparse.SUPPRESS}
        if not isinstance(default, bool) and name not in CHOICES:
            kw["metavar"] = name.upper()
        if isinstance(default, bool):
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = type(default)
            kw["choices"] = CHOICES.get(name)
        p.add_argument(flag, help=f"{docs.get(name, '')} (default {default!r})", **kw)


def add_run_arguments(p: argparse.ArgumentParser, train=(), bus=(), actor=(), piles: bool = True,
                      overrides: bool = True, flags: dict[str, str] | None = None, defaults: dict | None = None,
                      run_file: bool = True, preset: bool = False) -> None:
    """--run-config (unless not `run_file`), then the flags of the given fields of each section, --piles and the
    override flags (and with `preset`, --preset: a training entry point). `flags`: field → flag name where it
    differs; `defaults`: field → this entry point's default."""
    if preset:
        p.add_argument("--preset", default="shipped", choices=sorted(PRESETS),
                       help="training recipe (common.config.PRESETS): 'shipped' (default) the one every shipped "
                            "policy was trained with (3 boxes, Np 400/500/600, 5 epochs, row minibatches); "
                            "'paper' the literal reading of the paper (1 box, Np 600, the MDP switches off). "
                            "--piles, --set, --epochs given here win over it")
    if run_file:
        p.add_argument("--run-config", default=None, metavar="FILE",
                       help="a RunConfig JSON (the launcher's <run dir>/run.json); flags given here override it")
    for section, names in (("train", train), ("bus", bus), ("actor", actor)):
        add_fields(p, section, names, flags, defaults)
    if piles:
        p.add_argument("--piles", type=piles_arg, default=argparse.SUPPRESS, metavar="NP[,NP...]",
                       help="piles per field, Np; several (400,500,600): each episode draws one (default 600, or "
                            "the --preset's)")
    if overrides:
        p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                       help="PolicyConfig / PPOConfig overrides and MDP switches (EnvConfig, kept in the "
                            "checkpoints), e.g. policy.init_log_std=-1.6 ppo.gamma=0.98 env.cramped_landing=0")
        p.add_argument("--epochs", type=int, default=None, help="override PPOConfig.ppo_epochs")
        p.add_argument("--mini-batch", type=int, default=None, help="override PPOConfig.mini_batch_size")


def run_config(a: argparse.Namespace) -> RunConfig:
    """The RunConfig of `--run-config` (or the defaults), with every flag given in `a` applied."""
    try:
        path = getattr(a, "run_config", None)
        rc = RunConfig.load(path) if path else RunConfig()
    except ValueError as e:
        raise SystemExit(str(e)) from None
    given = vars(a)
    preset = preset_settings(given["preset"]) if given.get("preset") else {}
    parts = {}
    for section in SECTIONS:
        over = {k.split(".", 1)[1]: v for k, v in given.items() if k.startswith(section + ".")}
        if section == "train":
            piles = given.get("piles") or preset.get("piles")
            if piles:
                over.update(n_piles=max(piles), piles_draw=piles if len(set(piles)) > 1 else ())
            if preset:
                over["preset"] = given["preset"]
        parts[section] = dataclasses.replace(getattr(rc, section), **over)
    extra = list(preset.get("overrides", ())) + list(given.get("set") or [])
    extra += [f"ppo.{k}={v}" for k, v in (("ppo_epochs", given.get("epochs")), ("mini_batch_size",
                                                                               given.get("mini_batch"))) if v]
    out = RunConfig(**parts, overrides=rc.overrides + tuple(extra))
    parse_overrides(out.overrides)  # a bad --set fails here, with its message, not in a child process
    return out
