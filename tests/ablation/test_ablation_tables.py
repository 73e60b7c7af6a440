"""The ablation tables in code (amm_lightning/ablation/tables.py) against their configs and
the paper: every row's model option composes to exactly the row's switches and names
itself, the paper's numbers are transcribed right (checked against the paper's LaTeX when
it is present), and the sweep command / launcher configs are what the docs say."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from amm_lightning.ablation.__main__ import main as ablation_main
from amm_lightning.ablation.sweep import sweep_command
from amm_lightning.ablation.tables import (CONFIG_DIR, DESCRIPTIONS, METRICS, MODELS, SWITCH_KEYS, TABLES, config_text,
                                          get_table, write_configs)
from amm_lightning.train import CONF_DIR

CONF = Path(CONF_DIR)
PAPER = Path(__file__).resolve().parents[2].parent / "shared" / "paper" / "000_a3f1059c5966cfd8.txt"


def _compose_many(override_sets: list[list[str]]) -> list:
    """Compose several configs in one Hydra context, every interpolation resolved."""
    GlobalHydra.instance().clear()
    out = []
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        for overrides in override_sets:
            cfg = compose("train", overrides=overrides, return_hydra_config=True)
            HydraConfig.instance().set_config(cfg)
            body = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
            out.append((OmegaConf.create(OmegaConf.to_container(body, resolve=True)), cfg.hydra))
    GlobalHydra.instance().clear()
    return out


def test_every_model_option_is_listed_once():
    files = {p.stem for p in (CONF / "model" / "ablation").glob("*.yaml")}
    assert files == set(MODELS) == set(DESCRIPTIONS)
    assert CONFIG_DIR == CONF / "model" / "ablation"
    used = {r.model for t in TABLES.values() for r in t.rows}
    assert used == set(MODELS)  # no row config without a table row, no row without a config


def test_row_files_are_generated_from_the_tables():
    """One source: each YAML file is exactly the text tables.py generates (after editing a
    row, run `python -m amm_lightning.ablation tables --write-configs`)."""
    for model in MODELS:
        path = CONF / "model" / "ablation" / f"{model}.yaml"
        assert path.read_text() == config_text(model), (
            f"{path} differs from amm_lightning/ablation/tables.py: run "
            "`python -m amm_lightning.ablation tables --write-configs`")


def test_generated_files_set_exactly_the_tables_switches(tmp_path):
    assert {p.name for p in write_configs(tmp_path)} == {f"{m}.yaml" for m in MODELS}
    assert write_configs(tmp_path) == []  # nothing changed the second time
    for model, switches in MODELS.items():
        row = OmegaConf.load(tmp_path / f"{model}.yaml")
        assert row.ablation.row == model  # the row names itself (tags, run folder)
        assert dict(row.model.net) == switches, model  # every switch written out, nothing else
        assert OmegaConf.to_container(row)["defaults"] == ["/model/vae@model", "_self_"]
    assert "Tab. plta 'L_hop = 4' and 'gamma = 0.5'." in config_text("plta_only")  # the rows it runs
    (tmp_path / "full.yaml").write_text("# edited by hand\n")
    assert write_configs(tmp_path) == [tmp_path / "full.yaml"]


# (experiment, row): composing every row through the tiny experiment (and instantiating it)
# is tests/test_configs.py's job; here one row per switch kind and both schedules
COMPOSED = [("ablation/tiny", "baseline"), ("ablation/tiny", "gamma_learnable"), ("ablation/tiny", "full"),
            ("ablation/curriculum", "plta_lhop2")]


def test_rows_compose_to_their_switches_tagged(tmp_path):
    composed = _compose_many([[f"experiment={e}", f"model=ablation/{m}", "ablation.table=plta",
                               f"hydra.run.dir={tmp_path}"] for e, m in COMPOSED])
    for (experiment, model), (cfg, hydra_cfg) in zip(COMPOSED, composed):
        net = cfg.model.net
        assert {k: net[k] for k in SWITCH_KEYS} == MODELS[model], model
        assert cfg.ablation.row == model and cfg.ablation.table == "plta"
        assert model in cfg.tags and "table=plta" in cfg.tags
        assert cfg.test is True and cfg.optimized_metric == "test/ave"
        assert cfg.paths.export_dir.endswith("/export")  # ${paths.output_dir}/export: a bundle per row
        sweep = OmegaConf.to_container(hydra_cfg.sweep, resolve=False)
        assert sweep["subdir"] == "${hydra.job.num}_${ablation.row}"  # run folder <n>_<row>
        # the row sets the switches only: sizes come from the experiment
        if experiment == "ablation/tiny":
            assert (net.width, net.preset) == (48, "tiny")
        else:
            assert net.preset == "paper" and net.get("width") is None
            assert cfg.data.stages[-1].test == "DM_8192v_64f_test"  # the paper's test set


def test_full_row_is_the_default_model():
    vae = OmegaConf.load(CONF / "model" / "vae.yaml").net
    assert {k: vae[k] for k in SWITCH_KEYS} == MODELS["full"]


def test_rows_are_unique_and_numbers_complete():
    for t in TABLES.values():
        names = [r.name for r in t.rows]
        assert len(names) == len(set(names)), t.name
        for r in t.rows:
            assert set(r.paper) == set(t.test_sets), (t.name, r.name)
            for values in r.paper.values():
                assert len(values) == len(METRICS) and all(0 < v < 0.05 for v in values), (t.name, r.name)
            assert values[1] >= values[2] >= values[3]  # rho_abn^2 >= ^5 >= ^10 by definition


def test_same_config_same_paper_numbers():
    """A config that stands for rows of several tables: the paper prints the same numbers
    for it on the same test set (Baseline = L_hop 1 = No Normal, PLTA only = L_hop 4 =
    gamma 0.5, V_nor only = Enc2, Flex only = M1 = w/o TDGW, ...)."""
    seen: dict[tuple[str, str], tuple] = {}
    shared = 0
    for t in TABLES.values():
        for r in t.rows:
            for test_set, values in r.paper.items():
                key = (r.model, test_set)
                if key in seen:
                    shared += 1
                    assert seen[key][1] == values, (r.model, test_set, seen[key][0], f"{t.name}/{r.name}")
                else:
                    seen[key] = (f"{t.name}/{r.name}", values)
    assert shared >= 8


def _numbers(line: str) -> list[float]:
    return [float(x) for x in re.findall(r"\d+\.\d+", line)]


@pytest.mark.skipif(not PAPER.is_file(), reason=f"paper text not at {PAPER}")
def test_numbers_match_the_paper_latex():
    """Each row's numbers (all test sets, paper order) are one run of numbers on one line
    of its table in the paper's LaTeX."""
    text = PAPER.read_text()
    for t in TABLES.values():
        # the table environment around the table's label
        i = text.index("\\label{" + t.paper_label + "}")
        start = text.rfind("\\begin{table", 0, i)
        body = text[start:text.index("\\end{table", i)]
        lines = [_numbers(ln) for ln in body.splitlines() if "&" in ln]
        for r in t.rows:
            want = [v for s in t.test_sets for v in r.paper[s]]
            hit = any(want == nums[j:j + len(want)] for nums in lines for j in range(len(nums)))
            assert hit, f"{t.name}/{r.name}: {want} is on no line of {t.paper_label}"


def test_sweep_command_one_job_per_config_in_row_order():
    cmd = sweep_command("hybrid", tiny=True, overrides=["trainer.max_steps=5"], python="python")
    assert cmd[:5] == ["python", "-m", "amm_lightning.train", "-m", "experiment=ablation/tiny"]
    assert "ablation.table=hybrid" in cmd and cmd[-1] == "trainer.max_steps=5"
    models = next(a for a in cmd if a.startswith("model=")).removeprefix("model=").split(",")
    assert models == [f"ablation/{m}" for m in ["baseline", "flex_only", "plta_only", "vnor_only",
                                                "flex_tdgw", "m2_flex_plta", "m3_flex_plta_vnor", "full"]]
    sub = sweep_command("plta", rows=["lhop4", "gamma0.5", "lhop0"], python="python")
    assert "experiment=ablation/curriculum" in sub
    assert "model=ablation/plta_only,ablation/no_neighbourhood" in sub  # same config runs once
    with pytest.raises(KeyError, match="no row 'lhop9'"):
        sweep_command("plta", rows=["lhop9"])
    with pytest.raises(KeyError, match="unknown ablation table"):
        get_table("chunk")


def test_sweep_cli_prints_the_command(capsys):
    assert ablation_main(["sweep", "tdgw", "--tiny", "--print", "seed=3"]) == 0
    argv = shlex.split(capsys.readouterr().out.strip())
    assert argv[1:] == ["-m", "amm_lightning.train", "-m", "experiment=ablation/tiny", "ablation.table=tdgw",
                        "model=ablation/flex_only,ablation/flex_tdgw", "seed=3"]
    assert ablation_main(["sweep", "tdgw", "--rows", "nope", "--print"]) == 2
    assert "no row 'nope'" in capsys.readouterr().err


def test_launchers_local_default_and_slurm_config(tmp_path):
    """Locally a multirun uses Hydra's basic launcher; hydra/launcher=submitit_slurm composes
    without the plugin installed (it is only imported when the launcher is built)."""
    (local, local_h), (slurm, slurm_h) = _compose_many([
        ["experiment=ablation/tiny", f"hydra.run.dir={tmp_path}"],
        ["experiment=ablation/tiny", "hydra/launcher=submitit_slurm", f"hydra.run.dir={tmp_path}"]])
    assert local_h.launcher._target_ == "hydra._internal.core_plugins.basic_launcher.BasicLauncher"
    launcher = slurm_h.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    # the keys of the plugin's SlurmQueueConf (1.2.0); an unknown one would be refused by submitit
    assert set(launcher) == {
        "_target_", "submitit_folder", "timeout_min", "cpus_per_task", "gpus_per_node", "tasks_per_node",
        "mem_gb", "nodes", "name", "stderr_to_stdout", "partition", "qos", "comment", "constraint",
        "exclude", "gres", "cpus_per_gpu", "gpus_per_task", "mem_per_gpu", "mem_per_cpu", "account",
        "signal_delay_s", "max_num_timeout", "additional_parameters", "array_parallelism", "setup"}
    raw = OmegaConf.to_container(slurm_h.launcher, resolve=False)
    assert raw["submitit_folder"] == "${hydra.sweep.dir}/.submitit/%j"  # beside the sweep's run folders
    assert local.model == slurm.model  # the launcher changes nothing of the job


def test_docs_list_every_row_with_its_config():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "ABLATIONS.md").read_text()
    for t in TABLES.values():
        assert f"### `{t.name}`" in doc
        for r in t.rows:
            assert f"| `{r.name}` | {r.label} | `{r.option}` |" in doc, (t.name, r.name)
