"""The Python API's examples run as a user would run them: the script, and the notebook, executed."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from agent_runtime import api
from agent_runtime.core.errors import ScenarioError
from tests.procs import ROOT

pytestmark = [pytest.mark.processes, pytest.mark.timeout(300)]


def test_a_scenario_from_a_dict_is_checked_like_a_file():
    bad = {"h": 0.01, "t_final": 1.0, "agents": [{"id": 1, "A": [[0, 1]], "B": [[1]], "C": [[1]]}],
           "topology": {"graphs": {"g": {"undirected": []}}, "seqence": ["g"]}}
    with pytest.raises(ScenarioError) as info:
        api.scenario(bad)
    text = str(info.value)
    assert "seqence" in text and "did you mean 'sequence'" in text and "A" in text


def test_the_example_script_builds_runs_and_reads_back(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "build_and_run.py"), "--runs-dir",
                           str(tmp_path / "runs")], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "in-process reference: largest state deviation 0.0e+00 (identical)" in proc.stdout
    assert proc.stdout.count("recorded steps") == 3


def test_the_notebook_runs_the_paper_scenario(tmp_path, monkeypatch):
    monkeypatch.setenv("CONSENSUS_RUNS_DIR", str(tmp_path / "runs"))
    nbformat = pytest.importorskip("nbformat", reason="nbformat is in the test extra")
    nbclient = pytest.importorskip("nbclient", reason="nbclient is in the test extra")
    nb = nbformat.read(ROOT / "examples" / "paper.ipynb", as_version=4)
    client = nbclient.NotebookClient(nb, timeout=240, kernel_name="python3",
                                     resources={"metadata": {"path": str(ROOT / "examples")}})
    client.execute()
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "final outputs equal the reference" in outputs, outputs
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {})
               for c in nb.cells for o in c.get("outputs", [])), "the plot is shown"


def test_run_report_reads_the_run_back(tmp_path):
    spec = api.scenario(ROOT / "scenarios" / "paper.toml", t_final=1.0)
    report = api.run(spec, runs_dir=tmp_path / "runs", insecure=True)
    assert report.ok, report.summary
    assert report.monitor is not None and report.monitor.complete
    np.testing.assert_array_equal(report.final_outputs(), api.simulate(spec).y[-1])
    assert "(identical)" in report.summary
    # the verdict behind the summary, typed: the same text, every check passed, the reference bit for bit
    from agent_runtime.launch.verdict import CheckKind

    v = report.verdict
    assert v is not None and v.ok and v.exit_code == report.exit_code and report.summary == v.render() + "\n"
    assert [c.figures["deviation"] for c in v.checks if c.kind is CheckKind.REFERENCE] == [0.0]
    assert report.folder == report.recording.parent / report.run_id
