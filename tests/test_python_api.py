"""docs/python-api.md runs as written, and the calls it shows keep their promises.

The page's ``python`` blocks are run in order in one namespace, in an empty working directory:
a snippet that breaks (an API renamed, an ``assert`` that no longer holds) fails
:func:`test_python_api_page_runs`. The other tests check the same promises on their own
against an independent path: the table of a run in memory against the table the log reader
makes of its recording, the python-control system against the model's matrices, a block
update against the estimator fed sample by sample.
"""

import re
from pathlib import Path

import numpy as np
import pytest
from polars.testing import assert_frame_equal

import estimators
from estimators import BlockEstimator, WheelsetSample
from estimators.selftuning import SelfTuningLqr
from railsim import faults
from railsim.controllers import make_controller
from railsim.models import MODEL1_INPUTS, MODEL1_STATES, MODEL2_INPUTS, MODEL2_STATES, build_model
from railsim.params import ContactParams, RunSettings, VehicleParams
from railsim.recording import export_table
from railsim.run import record_run
from railsim.simulate import simulate

PAGE = Path(__file__).resolve().parents[1] / "docs" / "python-api.md"
BLOCK = re.compile(r"^```python\n(.*?)^```", re.DOTALL | re.MULTILINE)


def page_blocks() -> list[str]:
    return BLOCK.findall(PAGE.read_text(encoding="utf-8"))


def test_page_has_a_block_per_section():
    text = PAGE.read_text(encoding="utf-8")
    blocks = page_blocks()
    assert len(blocks) >= 4
    # every fenced block of the page is a python one the test runs (none silently skipped)
    assert text.count("```python") == len(blocks) == text.count("\n```\n")


def test_python_api_page_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__python_api__"}
    for i, block in enumerate(page_blocks()):
        code = compile(block, f"{PAGE.name}, python block {i + 1}", "exec")
        exec(code, namespace)
    out = capsys.readouterr().out
    assert "front_torque" in out and "block updates:" in out
    assert (tmp_path / "run.mcap").is_file() and (tmp_path / "est.parquet").is_file()


@pytest.mark.parametrize(
    "settings, controller",
    [
        (RunSettings(model=1, duration_s=3.0, seed=4), lambda: SelfTuningLqr(estimator="lse")),
        (
            RunSettings(
                model=2,
                track="curved",
                variation="B",
                duration_s=3.0,
                seed=5,
                faults=(
                    faults.parse_spec("dropout:front.yaw_rate:start=1,end=1.5"),
                    faults.parse_spec("saturation:rear.torque:limit=50"),
                ),
            ),
            lambda: make_controller("nominal"),
        ),
    ],
    ids=["model1-self-tuning", "model2-curved-faults"],
)
def test_to_polars_is_the_export_table_of_the_recording(tmp_path, settings, controller):
    result = simulate(settings, controller())
    in_memory = result.to_polars()
    path = tmp_path / "run.mcap"
    record_run(settings, controller(), path, controller_name="test")
    exported = export_table(path)
    assert in_memory.columns == exported.columns
    assert_frame_equal(in_memory, exported, check_exact=False, rel_tol=0, abs_tol=1e-12)
    # the columns hold what the result's arrays say (docs/log-format.md)
    rear = in_memory.filter(group=result.settings.wheelsets[-1])
    i = len(result.settings.wheelsets) - 1
    np.testing.assert_array_equal(rear["t_ns"], result.t_ns)
    np.testing.assert_array_equal(rear["yaw_rate_rad_s"], result.measured(rear["group"][0])[:, 2])
    np.testing.assert_array_equal(rear["torque_N_m"], result.u[:, i])
    np.testing.assert_array_equal(rear["conicity"], result.truth[:, i, 2])
    groups = set(in_memory["group"])
    assert groups == ({"front", "controller"} if settings.model == 1 else {"front", "rear", "body"})


@pytest.mark.parametrize("model", [1, 2])
def test_statespace_names_and_matrices(model):
    contact = ContactParams.wheel(6e6, 0.3)
    plant = build_model(model, VehicleParams(), (contact,) * model)
    sys = plant.statespace()
    states = MODEL1_STATES if model == 1 else MODEL2_STATES
    inputs = MODEL1_INPUTS if model == 1 else MODEL2_INPUTS
    assert sys.state_labels == sys.output_labels == list(states)
    assert sys.input_labels == list(inputs)
    np.testing.assert_array_equal(sys.A, plant.A)
    np.testing.assert_array_equal(sys.B, np.hstack([plant.B_u, plant.B_w, plant.B_d]))
    # the named input is the column the model's docstring says: torque on ψ̈ of its wheelset
    torque = sys.input_labels.index("torque" if model == 1 else "rear_torque")
    yaw_rate = sys.state_labels.index("yaw_rate" if model == 1 else "rear_yaw_rate")
    inertia = VehicleParams().wheelset.yaw_inertia_kg_m2
    assert sys.B[yaw_rate, torque] == pytest.approx(1.0 / inertia)


@pytest.mark.parametrize("name", ["lse", "lae", "lae-vff"])
def test_update_many_equals_update_sample_by_sample(name):
    result = simulate(RunSettings(model=1, duration_s=4.0, seed=6), make_controller("oracle"))
    yaw_rate, torque = result.z[:, 2], result.u[:, 0]
    kw = {"vehicle": result.settings.vehicle, "sample_rate_hz": result.settings.sample_rate_hz}
    block = estimators.create(name, **kw)
    assert isinstance(block, BlockEstimator)
    half = len(yaw_rate) // 2
    many = [block.update_many(yaw_rate[:half], torque[:half])]
    many.append(block.update_many(yaw_rate[half:], torque[half:]))
    single = estimators.create(name, **kw)
    one = np.array(
        [
            single.update(WheelsetSample(t_s=float(t), yaw_rate_rad_s=w, torque_N_m=u))
            for t, w, u in zip(result.t_s, yaw_rate, torque, strict=True)
        ],
        dtype=float,
    )
    got = np.concatenate([np.column_stack(m).astype(float) for m in many])
    np.testing.assert_array_equal(got, one)
    assert np.isfinite(one[-1, :4]).all() and np.ptp(one[:, 3]) > 0  # past the warm-up
    assert block.estimate == single.estimate
