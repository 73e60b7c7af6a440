"""The paper's DyMeshVAE-Flex ablation tables, defined once: table -> ordered rows -> the
model option that runs the row (conf/model/ablation/<option>.yaml), the switches it must
set, and the paper's numbers beside it (AVE, rho_abn^2, rho_abn^5, rho_abn^10, copied from
the paper's tables as numbers).

    hybrid  Tab. ablation_hybrid  Flex / PLTA / V_nor / TDGW, alone and cumulative
    plta    Tab. plta             L_hop 0..5 (gamma 0.5), gamma 0.3 / 0.5 / 0.7 / 1.0 / learn (L_hop 4)
    normal  Tab. normal_pe        no normals, Normal Enc1 / Enc2 / Enc3
    tdgw    Tab. tdgw             Flex without / with TDGW

L_hop numbering (docs/ABLATIONS.md): by Eq. hop_band L_hop = 1 already reaches 2 hops
(bands 0 and 1), but the paper's text calls its L_hop = 1 row "the original DyMeshVAE
setting" and that row's numbers equal the Baseline's. We follow the table and the text:
"L_hop = 0" is no neighbourhood layers (neighbourhood=none), "L_hop = 1" the conference
hard 1-ring mask (neighbourhood=one_ring, i.e. Band_0 alone), and L_hop = 2..5 the formula's
l_hop (bands 0..L, up to 2^L hops). Only this reading keeps both of the paper's equalities:
row 1 = Baseline and row 4 (the default, 16 hops) = "w/ (b) PLTA only". The formula's
l_hop = 1 (2 hops) has no row in the paper (run it with model.net.l_hop=1 on plta_only).

A row that appears in several tables (e.g. the Baseline is Tab. plta's L_hop = 1 and
Tab. normal_pe's "No Normal") is the same config there; tests check that the paper prints
the same numbers for it wherever it appears on the same test set.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

# The metrics a row reports, in the paper's column order (keys of modules.metrics).
METRICS: tuple[str, ...] = ("ave", "rho_abn_2", "rho_abn_5", "rho_abn_10")
METRIC_TITLES: dict[str, str] = {"ave": "AVE", "rho_abn_2": "rho_abn^2", "rho_abn_5": "rho_abn^5",
                                 "rho_abn_10": "rho_abn^10", "static_ave": "static AVE"}

TEST_8K = "DM_8192v_64f_test"
TEST_50K = "DM_50000v_64f_test"

# The switches every row sets (conf/model/ablation/<option>.yaml: model.net.<key>).
SWITCH_KEYS: tuple[str, ...] = ("chunking", "neighbourhood", "normal_mode", "tdgw", "l_hop", "gamma",
                                "gamma_learnable")


def _switches(chunking="holistic", neighbourhood="one_ring", normal_mode="none", tdgw=False, l_hop=4,
              gamma=0.5, gamma_learnable=False) -> dict:
    """Defaults: the Baseline (conference DyMeshVAE)."""
    return dict(chunking=chunking, neighbourhood=neighbourhood, normal_mode=normal_mode, tdgw=tdgw,
                l_hop=l_hop, gamma=gamma, gamma_learnable=gamma_learnable)


# Every model option of conf/model/ablation with its switches: the one place they are listed.
# The YAML files are generated from MODELS, DESCRIPTIONS and TABLES (``python -m
# amm_lightning.ablation tables --write-configs``; tests/ablation/test_ablation_tables.py checks
# that every file is the generated text).
MODELS: dict[str, dict] = {
    "baseline": _switches(),
    "flex_only": _switches(chunking="chunk"),
    "flex_tdgw": _switches(chunking="chunk", tdgw=True),
    "plta_only": _switches(neighbourhood="plta"),
    "vnor_only": _switches(normal_mode="enc2"),
    "m2_flex_plta": _switches(chunking="chunk", neighbourhood="plta"),
    "m3_flex_plta_vnor": _switches(chunking="chunk", neighbourhood="plta", normal_mode="enc2"),
    "full": _switches(chunking="chunk", neighbourhood="plta", normal_mode="enc2", tdgw=True),
    "no_neighbourhood": _switches(neighbourhood="none"),
    "plta_lhop2": _switches(neighbourhood="plta", l_hop=2),
    "plta_lhop3": _switches(neighbourhood="plta", l_hop=3),
    "plta_lhop5": _switches(neighbourhood="plta", l_hop=5),
    "plta_gamma03": _switches(neighbourhood="plta", gamma=0.3),
    "plta_gamma07": _switches(neighbourhood="plta", gamma=0.7),
    "plta_gamma10": _switches(neighbourhood="plta", gamma=1.0),
    "gamma_learnable": _switches(neighbourhood="plta", gamma=1.0, gamma_learnable=True),
    "normal_enc1": _switches(normal_mode="enc1"),
    "normal_enc3": _switches(normal_mode="enc3"),
}

# What each model option is, in words (the first comment lines of its YAML file).
DESCRIPTIONS: dict[str, str] = {
    "baseline": "Baseline (conference DyMeshVAE): holistic trajectory, 1-ring attention, no normals, no TDGW.",
    "flex_only": "w/ (a) Flex only = M1: 24-frame chunks; 1-ring attention, no normals, no TDGW.",
    "flex_tdgw": "w/ (a) Flex + (d) TDGW: chunks blended in the overlaps; 1-ring attention, no normals.",
    "plta_only": "w/ (b) PLTA only: holistic trajectory, PLTA (L_hop 4, gamma 0.5), no normals.",
    "vnor_only": "w/ (c) V_nor only: holistic trajectory, 1-ring attention, normals Enc2.",
    "m2_flex_plta": "M2 = M1 + (b): chunks + PLTA; no normals, no TDGW.",
    "m3_flex_plta_vnor": "M3 = M2 + (c): chunks + PLTA + normals Enc2; no TDGW.",
    "full": "Ours (Full): every component, the switches of conf/model/vae.yaml written out.",
    "no_neighbourhood": ("No neighbourhood layers at all (no PLTA / 1-ring blocks); holistic, no normals\n"
                         "(see docs/ABLATIONS.md for the L_hop numbering)."),
    "plta_lhop2": "PLTA with L_hop = 2 (bands 0..2: up to 4 hops), gamma 0.5; holistic, no normals.",
    "plta_lhop3": "PLTA with L_hop = 3 (bands 0..3: up to 8 hops), gamma 0.5; holistic, no normals.",
    "plta_lhop5": "PLTA with L_hop = 5 (bands 0..5: up to 32 hops), gamma 0.5; holistic, no normals.",
    "plta_gamma03": "PLTA, L_hop 4, hop decay gamma = 0.3; holistic, no normals.",
    "plta_gamma07": "PLTA, L_hop 4, hop decay gamma = 0.7; holistic, no normals.",
    "plta_gamma10": "PLTA, L_hop 4, gamma = 1.0 (every band weighs the same); holistic, no normals.",
    "gamma_learnable": "PLTA, L_hop 4, learnable band weights (initialised to ones); holistic, no normals.",
    "normal_enc1": "Normals concatenated with xyz before the positional encoding; baseline otherwise.",
    "normal_enc3": "Normals fused after the neighbourhood layers; baseline otherwise.",
}


@dataclass(frozen=True)
class Row:
    name: str  # row id inside its table (--rows), e.g. "lhop2"
    label: str  # the paper's row label
    model: str  # conf/model/ablation/<model>.yaml
    paper: dict[str, tuple[float, ...]]  # test set -> (AVE, rho_abn^2, rho_abn^5, rho_abn^10)

    @property
    def option(self) -> str:
        """The Hydra model choice: model=ablation/<model>."""
        return f"ablation/{self.model}"

    @property
    def switches(self) -> dict:
        return MODELS[self.model]

    def paper_metrics(self, test_set: str) -> dict[str, float] | None:
        values = self.paper.get(test_set)
        return None if values is None else dict(zip(METRICS, values))


@dataclass(frozen=True)
class Table:
    name: str  # python -m amm_lightning.ablation sweep <name>
    paper_label: str  # the paper's \label
    title: str
    test_sets: tuple[str, ...]  # the paper's test sets, first = the main one
    rows: tuple[Row, ...] = field(default_factory=tuple)
    note: str = ""

    def row(self, name: str) -> Row:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(f"table {self.name!r} has no row {name!r}; rows: {', '.join(r.name for r in self.rows)}")

    def models(self, rows: list[str] | None = None) -> list[str]:
        """The distinct model options of the given rows (all by default), in row order: a
        row the paper repeats (M1 = Flex only) runs once."""
        picked = self.rows if rows is None else [self.row(n) for n in rows]
        seen: list[str] = []
        for r in picked:
            if r.model not in seen:
                seen.append(r.model)
        return seen


def _row(name: str, label: str, model: str, *per_set: tuple[str, tuple[float, ...]]) -> Row:
    return Row(name, label, model, dict(per_set))


TABLES: dict[str, Table] = {
    "hybrid": Table(
        "hybrid", "tab:ablation_hybrid", "Comprehensive ablation of DyMeshVAE-Flex's components",
        (TEST_8K, TEST_50K),
        (
            _row("baseline", "Baseline", "baseline",
                 (TEST_8K, (0.0126, 0.0080, 0.0023, 0.0012)), (TEST_50K, (0.0143, 0.0175, 0.0030, 0.0013))),
            _row("flex_only", "w/ (a) Flex only", "flex_only",
                 (TEST_8K, (0.0070, 0.0076, 0.0021, 0.0010)), (TEST_50K, (0.0086, 0.0169, 0.0029, 0.0012))),
            _row("plta_only", "w/ (b) PLTA only", "plta_only",
                 (TEST_8K, (0.0102, 0.0047, 0.0008, 0.0004)), (TEST_50K, (0.0122, 0.0104, 0.0016, 0.0005))),
            _row("vnor_only", "w/ (c) V_nor only", "vnor_only",
                 (TEST_8K, (0.0115, 0.0051, 0.0010, 0.0006)), (TEST_50K, (0.0130, 0.0110, 0.0018, 0.0007))),
            _row("flex_tdgw", "w/ (a) Flex (d) TDGW", "flex_tdgw",
                 (TEST_8K, (0.0066, 0.0075, 0.0020, 0.0010)), (TEST_50K, (0.0082, 0.0167, 0.0028, 0.0012))),
            _row("m1", "M1: Baseline + (a)", "flex_only",
                 (TEST_8K, (0.0070, 0.0076, 0.0021, 0.0010)), (TEST_50K, (0.0086, 0.0169, 0.0029, 0.0012))),
            _row("m2", "M2: M1 + (b)", "m2_flex_plta",
                 (TEST_8K, (0.0063, 0.0042, 0.0006, 0.0003)), (TEST_50K, (0.0079, 0.0097, 0.0015, 0.0004))),
            _row("m3", "M3: M2 + (c)", "m3_flex_plta_vnor",
                 (TEST_8K, (0.0054, 0.0035, 0.0005, 0.0002)), (TEST_50K, (0.0070, 0.0090, 0.0014, 0.0002))),
            _row("full", "Ours (Full)", "full",
                 (TEST_8K, (0.0047, 0.0035, 0.0005, 0.0002)), (TEST_50K, (0.0063, 0.0090, 0.0014, 0.0002))),
        ),
        note="M1 is the same model as 'w/ (a) Flex only' (the paper prints the same numbers); it runs once.",
    ),
    "plta": Table(
        "plta", "tab:plta", "PLTA hyper-parameters: number of hop bands L_hop, hop decay gamma",
        (TEST_8K,),
        (
            _row("lhop0", "L_hop = 0", "no_neighbourhood", (TEST_8K, (0.0287, 0.0293, 0.0080, 0.0031))),
            _row("lhop1", "L_hop = 1", "baseline", (TEST_8K, (0.0126, 0.0080, 0.0023, 0.0012))),
            _row("lhop2", "L_hop = 2", "plta_lhop2", (TEST_8K, (0.0115, 0.0066, 0.0014, 0.0006))),
            _row("lhop3", "L_hop = 3", "plta_lhop3", (TEST_8K, (0.0105, 0.0052, 0.0010, 0.0005))),
            _row("lhop4", "L_hop = 4", "plta_only", (TEST_8K, (0.0102, 0.0047, 0.0008, 0.0004))),
            _row("lhop5", "L_hop = 5", "plta_lhop5", (TEST_8K, (0.0104, 0.0047, 0.0007, 0.0004))),
            _row("gamma0.3", "gamma = 0.3", "plta_gamma03", (TEST_8K, (0.0100, 0.0049, 0.0010, 0.0005))),
            _row("gamma0.5", "gamma = 0.5", "plta_only", (TEST_8K, (0.0102, 0.0047, 0.0008, 0.0004))),
            _row("gamma0.7", "gamma = 0.7", "plta_gamma07", (TEST_8K, (0.0111, 0.0047, 0.0007, 0.0004))),
            _row("gamma1.0", "gamma = 1.0", "plta_gamma10", (TEST_8K, (0.0120, 0.0060, 0.0010, 0.0006))),
            _row("gamma_learn", "gamma = learn", "gamma_learnable", (TEST_8K, (0.0115, 0.0048, 0.0008, 0.0005))),
        ),
        note=("Holistic trajectory, no normals (the L_hop = 4 / gamma = 0.5 row equals Tab. ablation_hybrid's "
              "'PLTA only'). 'L_hop = 0' = no neighbourhood layers, 'L_hop = 1' = the conference 1-ring "
              "mask; see docs/ABLATIONS.md. The paper says '64-frame sequences'; its numbers equal the "
              f"{TEST_8K} column of Tab. ablation_hybrid."),
    ),
    "normal": Table(
        "normal", "tab:normal_pe", "Vertex-normal injection: none, Enc1 (before PE), Enc2 (before "
        "the neighbourhood layers), Enc3 (after them)",
        (TEST_8K,),
        (
            _row("none", "No Normal", "baseline", (TEST_8K, (0.0126, 0.0080, 0.0023, 0.0012))),
            _row("enc1", "Normal Enc1", "normal_enc1", (TEST_8K, (0.0158, 0.0123, 0.0030, 0.0017))),
            _row("enc2", "Normal Enc2", "vnor_only", (TEST_8K, (0.0115, 0.0051, 0.0010, 0.0006))),
            _row("enc3", "Normal Enc3", "normal_enc3", (TEST_8K, (0.0118, 0.0059, 0.0013, 0.0007))),
        ),
        note="On the Baseline (holistic, 1-ring); 'No Normal' is the Baseline, 'Normal Enc2' = 'w/ (c) V_nor only'.",
    ),
    "tdgw": Table(
        "tdgw", "tab:tdgw", "Time-Dependent Gradient Weighting at chunk boundaries",
        (TEST_8K,),
        (
            _row("without", "w/o TDGW", "flex_only", (TEST_8K, (0.0070, 0.0076, 0.0021, 0.0010))),
            _row("with", "w/ TDGW", "flex_tdgw", (TEST_8K, (0.0066, 0.0075, 0.0020, 0.0010))),
        ),
        note="On Flex (chunks), 1-ring, no normals: the same runs as Tab. ablation_hybrid's Flex rows.",
    ),
}


def get_table(name: str) -> Table:
    if name not in TABLES:
        raise KeyError(f"unknown ablation table {name!r}; tables: {', '.join(TABLES)}")
    return TABLES[name]


# ----------------------------------------------------------------- conf/model/ablation/*.yaml

CONFIG_DIR = Path(__file__).resolve().parents[2] / "conf" / "model" / "ablation"
_CONFIG_HEADER = """\
# Generated by `python -m amm_lightning.ablation tables --write-configs` from
# amm_lightning/ablation/tables.py: edit the row there, not here. Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_
"""


def _yaml_scalar(v) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


def _quoted_and(labels: list[str]) -> str:
    quoted = [f"'{x}'" for x in labels]
    return quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} and {quoted[-1]}"


def config_text(model: str) -> str:
    """conf/model/ablation/<model>.yaml as generated: what the option is, the table rows it
    runs, and its switches (every SWITCH_KEYS entry written out, nothing else)."""
    uses = [f"Tab. {t.paper_label.removeprefix('tab:')} {_quoted_and(labels)}" for t in TABLES.values()
            if (labels := [r.label for r in t.rows if r.model == model])]
    head = [f"# {line}" for line in DESCRIPTIONS[model].split("\n")] + [f"# {', '.join(uses)}."]
    net = [f"    {k}: {_yaml_scalar(MODELS[model][k])}" for k in SWITCH_KEYS]
    return "\n".join(["# @package _global_", *head, _CONFIG_HEADER, "ablation:", f"  row: {model}",
                      "model:", "  net:", *net]) + "\n"


def write_configs(folder: Path = CONFIG_DIR) -> list[Path]:
    """(Re)write every model option's YAML file; returns the files that changed."""
    changed = []
    for model in MODELS:
        path = Path(folder) / f"{model}.yaml"
        text = config_text(model)
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)
            changed.append(path)
    return changed
