"""A generated corpus of bad (and valid) specs and command lines for tests/cli/test_corpus.py.

Each case is (id, argv builder, expectation). The spec cases come from the repository's own specs:
every scalar leaf of the test assets and, from every shipped spec, each field path not covered yet
(so every schema section and every policy structure appears) is replaced by a mapping (a type
error); every numeric leaf of two small specs is set to NaN or ±inf with --set; then hand-written
cases for what generation cannot reach (unknown kinds, sizes, aliases, encodings, paths, options).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
ASSETS = ROOT / "tests" / "assets"
BASE = ASSETS / "di_projection.yaml"
MPC = ASSETS / "di_mpc.yaml"
ARCH = "needs validate-builds-everything from branch arch"
#: the field (or phrase) each section-1 case must name
S1_FIELD = {'s1-Q-length': 'policy.cost.Q', 's1-learn-S': 'policy.learn', 's1-metric-typo': 'eval.metrics', 's1-operating-point': 'policy.model', 's1-std-length': 'disturbance', 's1-reduced-unknown': 'policy.model', 's1-duplicate-key': 'duplicate key', 's1-negative-std': 'disturbance', 's1-discard-ge-horizon': 'discard', 's1-string-number': 'train.iterations', 's1-bool-seed': 'seed', 's1-zero-direction': 'direction', 's1-huge-dt': 'dt', 's1-fleet-1e9': 'fleet', 's1-loss-Q-length': 'objective.loss.Q'}


@dataclass
class Case:
    id: str
    #: the spec file's text (written to <tmp>/<id>.yaml) or None
    text: str | bytes | None = None
    #: argv after `e2eqp`; "{spec}" is the written file, "{tmp}" the case's folder
    argv: list[str] = field(default_factory=lambda: ["validate", "{spec}"])
    exit: int = 2
    #: strings the output must contain ("{spec}" expands); file, field and line for spec errors
    expect: list[str] = field(default_factory=list)
    xfail: str | None = None
    #: "fifo" | "dir" | None: make the spec path something other than a file
    special: str | None = None
    #: run as a real process with a hard timeout (a case that may hang must not be interrupted
    #: in-process: an alarm inside the CLI runner's stream swap breaks pytest's output)
    process: bool = False


def _leaves(node, path=()):
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            yield from _leaves(v, path + (k.value,))
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            yield from _leaves(v, path + (i,))
    else:
        yield path, node


def _dotted(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (("." if out else "") + str(p))
    return out


def _norm(path) -> tuple:
    return tuple(p for p in path if not isinstance(p, int))


# leaves whose replacement by a mapping is not an error of that field (a free-form value)
_FREE = {("sweep", "values"), ("description",)}


def type_error_cases() -> list[Case]:
    cases, seen = [], set()
    files = [BASE, MPC, ASSETS / "di_lmi_gain.yaml"] + sorted((ROOT / "specs").glob("*.yaml"))
    for f in files:
        text = f.read_text()
        for path, node in _leaves(yaml.compose(text)):
            if not path or _norm(path)[:2] in _FREE or _norm(path)[:1] in _FREE:
                continue
            key = _norm(path) + ((node.value,) if path[-1] in ("kind", "structure") else ())
            if f not in (BASE, MPC) and key in seen:
                continue
            seen.add(key)
            s, e = node.start_mark.index, node.end_mark.index
            bad = text[:s] + "{bogus: 1}" + text[e:]
            line = node.start_mark.line + 1
            # a mapping where a kind tag is expected is reported at the section (one line up or the same)
            tag = f"={node.value}" if path[-1] in ("kind", "structure") else ""
            cases.append(Case(id=f"type-{f.stem}-{_dotted(path)}{tag}", text=bad,
                              expect=["{spec}", _dotted(path[:-1]) if path[-1] in ("kind", "structure") else _dotted(path),
                                      f"line {line}"]))
    return cases


def nan_cases() -> list[Case]:
    cases = []
    for f in (BASE, MPC):
        for i, (path, node) in enumerate(_leaves(yaml.compose(f.read_text()))):
            if node.tag != "tag:yaml.org,2002:float" and node.tag != "tag:yaml.org,2002:int":
                continue
            if path[:1] == ("seed",) or path[-1:] == ("name",) or any(isinstance(p, int) for p in path):
                continue  # --set addresses fields, not list items
            val = (".nan", ".inf", "-.inf")[i % 3]
            cases.append(Case(id=f"nan-{f.stem}-{_dotted(path)}", text=f.read_text(),
                              argv=["validate", "{spec}", "--set", f"{_dotted(path)}={val}"],
                              expect=["{spec}", _dotted(path), "from --set"]))
    return cases


def _with(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def hand_cases() -> list[Case]:
    b = BASE.read_text()
    m = MPC.read_text()
    C = []
    # unknown names, each section
    for fld, val, exp in [
        ("plant.kind", "duble_integrator", "Did you mean `double_integrator`"),
        ("policy.structure", "projektion", "projection"),
        ("disturbance.kind", "gausian", "gaussian"),
        ("estimator.kind", "luenberg", "luenberger"),
        ("objective.over_plants", "meen", "mean"),
        ("objective.over_disturbances", "maxx", "max"),
        ("objective.loss.kind", "quadratik", "quadratic"),
        ("train.optimizer", "adamm", "adam"),
        ("train.lr_schedule", "cosin", "cosine"),
        ("dtype", "float16", "float64"),
    ]:
        C.append(Case(id=f"unknown-{fld}", text=b, argv=["validate", "{spec}", "--set", f"{fld}={val}"],
                      expect=["{spec}", fld.rsplit(".", 1)[0] if fld.endswith((".kind", ".structure")) else fld, "from --set", exp]))
    # misspelled keys in the file, one per section
    for old, new, fld, line in [
        ("seed: 1", "sed: 1", "sed", 2),
        ("params: {dt: 0.1}", "param: {dt: 0.1}", "plant.param", 3),
        ("states: {position", "state: {position", "initial_state.state", 5),
        ("hidden: 8", "hiden: 8", "policy.hiden", 6),
        ("horizon: 30", "horizn: 30", "objective.horizn", 8),
        ("loss: {kind: quadratic, Q: 1.0, R: 0.1}", "loss: {kind: quadratic, Q: 1.0, RR: 0.1}", "objective.loss.RR", 9),
        ("iterations: 20", "iteration: 20", "train.iteration", 10),
        ("log: {rollouts: 2, every: 5}", "log: {rollout: 2, every: 5}", "log.rollout", 11),
        ("eval: {fleet: 64}", "eval: {flet: 64}", "eval.flet", 12),
    ]:
        C.append(Case(id=f"misspelled-{fld}", text=_with(b, old, new), expect=["{spec}", fld, f"line {line}", "unknown field"]))
    C.append(Case(id="misspelled-estimator", text=b + "estimator: {kind: none, gain: 1}\n", expect=["{spec}", "estimator", "line 13"]))
    C.append(Case(id="misspelled-disturbance", text=b + "disturbance: {kind: gaussian, stdd: 0.1}\n", expect=["{spec}", "disturbance.stdd", "line 13"]))
    C.append(Case(id="misspelled-sweep", text=b + "sweep: {pth: seed, values: [1]}\n", expect=["{spec}", "sweep.pth", "line 13"]))
    # sizes and signs
    for fld, val in [("train.iterations", -1), ("train.rollouts", 0), ("train.plants", 0), ("objective.horizon", 0),
                     ("policy.hidden", 0), ("eval.fleet", 0), ("log.every", 0), ("train.lr", -0.1), ("train.checkpoint_every", 0),
                     ("plant.params.dt", 0), ("plant.params.dt", -0.1), ("log.rollouts", -1), ("eval.horizon", 0)]:
        C.append(Case(id=f"size-{fld}={val}", text=b, argv=["validate", "{spec}", "--set", f"{fld}={val}"],
                      expect=["{spec}", fld, "from --set"]))
    C.append(Case(id="size-mpc-horizon-0", text=m, argv=["validate", "{spec}", "--set", "policy.horizon=0"],
                  expect=["{spec}", "policy.horizon", "from --set"]))
    C.append(Case(id="size-bounds-lo>hi", text=_with(m, "lo: [-1.0], hi: [1.0]", "lo: [1.0], hi: [-1.0]"),
                  expect=["{spec}", "policy.input_bounds", "line 12"]))
    C.append(Case(id="size-uniform-lo>hi", text=_with(b, "uniform: [-1, 1]", "uniform: [1, -1]"),
                  expect=["{spec}", "initial_state.states.position", "line 5"]))
    # wrong types through --set
    for fld, val in [("train.iterations", "ten"), ("train.iterations", "[1, 2]"), ("train.lr", "{a: 1}"), ("policy.hidden", "1.5"),
                     ("eval.fleet", "many"), ("log.signals", "[state, smell]"), ("eval.radii", "fast"), ("name", "[a]")]:
        C.append(Case(id=f"type-set-{fld}={val}", text=b, argv=["validate", "{spec}", "--set", f"{fld}={val}"],
                      expect=["{spec}", fld.split(".")[0], "from --set"]))
    # aliases and anchors
    C.append(Case(id="alias-bad-value", text=b.replace("name: di_projection", "name: di_projection\nbad: &b ten") .replace(
        "iterations: 20", "iterations: *b"), expect=["{spec}", "bad", "line 2"]))
    C.append(Case(id="alias-undefined", text=_with(b, "iterations: 20", "iterations: *nowhere"), expect=["{spec}", "invalid YAML", "line 10"]))
    C.append(Case(id="alias-merge-unknown-key", text=_with(b, "eval: {fleet: 64}", "base: &e {fleet: 64, flet: 1}\neval: *e"),
                  expect=["{spec}", "base", "line 12"]))
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}]\n"
        for i in range(8))
    C.append(Case(id="alias-bomb", text=b + bomb, expect=["{spec}", "alias"], process=True))
    # encodings
    C.append(Case(id="enc-latin1", text=b.encode().replace(b"seed: 1", b"seed: 1\ndescription: caf\xe9"), expect=["{spec}", "not UTF-8", "line 3"]))
    C.append(Case(id="enc-utf16", text=b.encode("utf-16"), expect=["{spec}", "not UTF-8", "line 1"]))
    C.append(Case(id="enc-nul", text=b.encode().replace(b"seed: 1", b"seed: 1\x00"), expect=["{spec}", "line 2"]))
    C.append(Case(id="enc-binary", text=bytes(range(256)) * 4, expect=["{spec}", "not UTF-8"]))
    C.append(Case(id="yaml-tabs", text=_with(b, "seed: 1", "seed:\t\t1\n\tx: 2"), expect=["{spec}", "invalid YAML", "line"]))
    C.append(Case(id="yaml-list-top", text="- a\n- b\n", expect=["{spec}", "mapping"]))
    C.append(Case(id="yaml-scalar-top", text="hello\n", expect=["{spec}", "mapping"]))
    C.append(Case(id="yaml-python-tag", text=b + "x: !!python/object/apply:os.system [echo hi]\n", expect=["{spec}", "invalid YAML", "line 13"]))
    C.append(Case(id="yaml-empty", text="", expect=["{spec}", "name", "missing"]))
    # paths
    C.append(Case(id="path-missing", text=None, argv=["validate", "{tmp}/nothing.yaml"], expect=["nothing.yaml", "no such file"]))
    C.append(Case(id="path-dir", text=None, argv=["validate", "{tmp}"], expect=["is a directory"]))
    C.append(Case(id="path-fifo", text=None, special="fifo", expect=["{spec}", "not a regular file"]))
    C.append(Case(id="path-dev-zero", text=None, argv=["validate", "/dev/zero"], expect=["/dev/zero", "not a regular file"]))
    C.append(Case(id="path-dev-zero-train", text=None, argv=["train", "/dev/zero", "-q"], expect=["/dev/zero", "not a regular file"]))
    C.append(Case(id="path-dev-zero-eval", text=None, argv=["eval", "/dev/zero"], expect=["/dev/zero", "not a regular file"]))
    C.append(Case(id="path-name-dotdot", text=_with(b, "name: di_projection", "name: '..'"), expect=["{spec}", "name (line 1)"]))
    C.append(Case(id="path-name-dot", text=_with(b, "name: di_projection", "name: ."), expect=["{spec}", "name (line 1)"]))
    C.append(Case(id="path-name-slash", text=_with(b, "name: di_projection", "name: a/b"), expect=["{spec}", "name", "line 1"]))
    C.append(Case(id="path-name-set-dotdot", text=b, argv=["train", "{spec}", "--set", "name=..", "--out", "{tmp}/o", "-q"],
                  expect=["{spec}", "name (from --set)"]))
    C.append(Case(id="path-cvxpy-outside", text=_with(b, "policy: {structure: projection, hidden: 8, init_scale: 0.5}",
                                                     "policy: {structure: cvxpy, problem: '../x.py:f', theta: [], observation: [x]}"),
                  expect=["{spec}", "policy.problem (line 6)", "--trust-code"]))
    C.append(Case(id="path-cvxpy-absolute", text=_with(b, "policy: {structure: projection, hidden: 8, init_scale: 0.5}",
                                                      "policy: {structure: cvxpy, problem: '/etc/x.py:f', theta: [], observation: [x]}"),
                  expect=["{spec}", "policy.problem (line 6)", "--trust-code"]))
    C.append(Case(id="path-out-under-a-file", text=b, argv=["train", "{spec}", "--out", "{spec}/runs", "-q", "--set", "train.iterations=1"],
                  expect=["--out"]))
    C.append(Case(id="path-resume-missing", text=None, argv=["train", "--resume", "{tmp}/nope", "-q"], expect=["nope"]))
    C.append(Case(id="path-resume-not-a-run", text=None, argv=["train", "--resume", "{tmp}", "-q"], expect=["not a run directory"]))
    C.append(Case(id="path-eval-not-a-run", text=None, argv=["eval", "{tmp}"], expect=["not a run directory"]))
    C.append(Case(id="path-show-missing", text=None, argv=["show", "{tmp}/x.yaml"], expect=["no such file"]))
    C.append(Case(id="path-report-missing", text=None, argv=["report", "{tmp}/x.yaml"], expect=["no such"]))
    # command-line inputs
    for i, (argv, exp) in enumerate([
        (["validate", "{spec}", "--set", "train.iterations"], "expected dotted.path=value"),
        (["validate", "{spec}", "--set", "=5"], "empty field name"),
        (["validate", "{spec}", "--set", "train..lr=1"], "empty field name"),
        (["validate", "{spec}", "--set", "train.lr=[1"], "not valid YAML"),
        (["validate", "{spec}", "--set", "seed.x=1"], "not a section"),
        (["validate", "{spec}", "--set", "nosuch=1"], "nosuch"),
        (["validate", "{spec}", "--seed", "abc"], "--seed"),
        (["eval", "{spec}", "--fleet", "0"], "--fleet"),
        (["eval", "{spec}", "--fleet", "-3"], "--fleet"),
        (["eval", "{spec}", "--fleet", "many"], "--fleet"),
        (["sweep", "{spec}", "--workers", "0"], "--workers"),
        (["sweep", "{spec}"], "no `sweep:` section"),
        (["reproduce", "--only", "robustt"], "Did you mean `robust`"),
        (["trian", "{spec}"], "No such command"),
        (["train", "{spec}", "--bogus"], "No such option"),
        (["validate"], "give at least one spec"),
        (["train", "-q"], "give a spec file"),
        (["eval", "{spec}", "--untrained", "--fleet", "10", "--set", "eval.disturbance={kind: sinusoid_bank, n_frequencies: 7}"], "multiple of 7"),
        (["eval", "{spec}", "--untrained", "--set", "eval.metrics=[landing]"], "eval.metrics"),
    ]):
        C.append(Case(id=f"cli-{i:02d}-{' '.join(a for a in argv[:1] + argv[2:4])}", text=b, argv=argv, expect=[exp]))
    # section-1 items: validate builds everything train builds, so these fail at validate (with the field)
    for cid, txt, argv in [
        ("s1-Q-length", m, ["validate", "{spec}", "--set", "policy.cost.Q=[1, 1, 1]"]),
        ("s1-learn-S", m, ["validate", "{spec}", "--set", "policy.learn=[S]"]),
        ("s1-metric-typo", b, ["validate", "{spec}", "--set", "eval.metrics=[landin]"]),
        ("s1-operating-point", m, ["validate", "{spec}", "--set", "policy.model={operating_point: hover}"]),
        ("s1-std-length", b, ["validate", "{spec}", "--set", "disturbance={kind: gaussian, std: [0.1, 0.1, 0.1]}"]),
        ("s1-reduced-unknown", m, ["validate", "{spec}", "--set", "policy.model={reduced: nonsense}"]),
        ("s1-duplicate-key", b + "seed: 2\n", ["validate", "{spec}"]),
        ("s1-negative-std", b, ["validate", "{spec}", "--set", "disturbance={kind: gaussian, std: -0.1}"]),
        ("s1-discard-ge-horizon", b, ["validate", "{spec}", "--set", "objective.loss.discard=30"]),
        ("s1-string-number", _with(b, "iterations: 20", 'iterations: "5"'), ["validate", "{spec}"]),
        ("s1-bool-seed", _with(b, "seed: 1", "seed: true"), ["validate", "{spec}"]),
        ("s1-zero-direction", b, ["validate", "{spec}", "--set", "disturbance={kind: sinusoid_bank, direction: [0]}"]),
        ("s1-huge-dt", b, ["validate", "{spec}", "--set", "plant.params.dt=1.0e+300"]),
        ("s1-fleet-1e9", b, ["validate", "{spec}", "--set", "eval.fleet=1000000000"]),
        ("s1-loss-Q-length", b, ["validate", "{spec}", "--set", "objective.loss.Q=[1, 1, 1, 1, 1]"]),
    ]:
        C.append(Case(id=cid, text=txt, argv=argv, expect=["{spec}", S1_FIELD[cid]]))
    return C


def valid_cases() -> list[Case]:
    # the shipped specs are validated where they lie (some name files beside them: extends, an MJCF model)
    C = [Case(id=f"valid-{p.stem}", text=None, argv=["validate", str(p)], exit=0, expect=["ok "])
         for p in sorted((ROOT / "specs").glob("*.yaml"))]
    C += [Case(id=f"valid-asset-{p.stem}", text=p.read_text(), exit=0, expect=["ok "]) for p in (BASE, MPC, ASSETS / "di_lmi_gain.yaml")]
    b = BASE.read_text()
    for i, ov in enumerate(["train.iterations=1", "train.lr=1e-3", "seed=7", "policy.hidden=4", "train.optimizer=sgd",
                            "disturbance={kind: gaussian, std: 0.1}", "objective.over_plants={kind: entropic, beta: 2}",
                            "eval.fleet=10", "train.lr_schedule=cosine", "dtype=float32"]):
        C.append(Case(id=f"valid-set-{i}-{ov.split('=')[0]}", text=b, argv=["validate", "{spec}", "--set", ov], exit=0, expect=["ok "],
                      ))
    C.append(Case(id="valid-utf8-bom", text=b"\xef\xbb\xbf" + b.encode(), exit=0, expect=["ok "]))
    C.append(Case(id="valid-utf8-text", text=_with(b, "seed: 1", "seed: 1\ndescription: café — ρ_p(ρ_w(J))"), exit=0, expect=["ok "]))
    C.append(Case(id="valid-show", text=b, argv=["show", "{spec}"], exit=0, expect=["hidden: 8"]))
    return C


def all_cases() -> list[Case]:
    return type_error_cases() + nan_cases() + hand_cases() + valid_cases()
