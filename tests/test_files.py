"""Adapter folders: round trip, fingerprint and corruption checks, atomic writes."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
import torch

import stplug
from stplug.adapter_files import CONFIG_NAME, WEIGHTS_NAME
from stplug.testing import max_abs_diff, randomise_adapter
from stplug.toys import TINY, TOYS, Toy, ToySize
from stplug.utils import atomic_folder


def trained_model(toy: Toy, config: stplug.STConfig | None = None) -> stplug.STModel:
    torch.manual_seed(0)
    model = stplug.attach(toy.build(TINY), toy.tap(TINY), config or stplug.STConfig())
    randomise_adapter(model)
    return model.eval()


def test_round_trip_reproduces_outputs_exactly(toy: Toy, fusion: str, tmp_path: Path) -> None:
    model = trained_model(toy, stplug.STConfig(fusion=fusion))
    batch = toy.inputs(TINY, 3, seed=1)
    with torch.no_grad():
        expected = model(batch)
    assert max_abs_diff(expected, model.planner(batch)) > 1e-4
    path = model.save_adapter(tmp_path / "adapter")
    assert sorted(p.name for p in path.iterdir()) == sorted([CONFIG_NAME, WEIGHTS_NAME])
    torch.manual_seed(99)  # another seed: a fresh adapter would differ
    other = stplug.load_adapter(model.unload(), path).eval()
    with torch.no_grad():
        assert max_abs_diff(other(batch), expected) == 0.0
    assert other.config == model.config
    assert other.tap == model.tap
    assert all(p.requires_grad for p in other.adapter.parameters())


def test_train_modules_are_saved_and_restored(tmp_path: Path) -> None:
    toy = TOYS["pluto"]
    model = trained_model(toy, stplug.STConfig(train_modules=("trajectory_head",)))
    batch = toy.inputs(TINY, 2, seed=2)
    with torch.no_grad():
        expected = model(batch)
    model.save_adapter(tmp_path / "a")
    fresh_planner = toy.build(TINY).eval()
    fresh_planner.load_state_dict(model.planner.state_dict())
    with torch.no_grad():
        assert max_abs_diff(stplug.load_adapter(fresh_planner, tmp_path / "a")(batch), expected) == 0.0


def test_saved_config_is_readable_json(tmp_path: Path) -> None:
    model = trained_model(TOYS["upstream_pluto"])
    model.save_adapter(tmp_path / "a")
    data = json.loads((tmp_path / "a" / CONFIG_NAME).read_text())
    assert data["stplug_version"] == stplug.__version__
    assert stplug.Tap.from_dict(data["tap"]) == model.tap
    assert data["fingerprint"]["planner"] == "UpstreamPlutoShaped"
    assert data["config"]["fusion"] == "sum"


def test_adapter_for_another_backbone_is_rejected(tmp_path: Path) -> None:
    model = trained_model(TOYS["pluto"])
    model.save_adapter(tmp_path / "a")
    bigger = TOYS["pluto"].build(ToySize(d=32))
    with pytest.raises(
        stplug.AdapterFileError,
        match=r"saved for another planner: d_model: adapter made for 16, this planner has 32.*module 'decoder'",
    ):
        stplug.load_adapter(bigger, tmp_path / "a")
    assert all(p.requires_grad for p in bigger.parameters())  # a failed load leaves the planner as it was
    with pytest.raises(stplug.AdapterFileError, match="was made for PlutoShaped, not PlanTFShaped"):
        stplug.load_adapter(TOYS["plantf"].build(TINY), tmp_path / "a")
    with pytest.raises(stplug.AdapterFileError, match="was made for PlutoShaped, not "):
        stplug.load_adapter(TOYS["single"].build(TINY), tmp_path / "a")
    unchecked = stplug.load_adapter(TOYS["pluto"].build(TINY), tmp_path / "a", check_fingerprint=False)
    unchecked.unload()
    wider = TOYS["pluto"].build(ToySize(decoder_layers=2))
    with pytest.raises(stplug.AdapterFileError, match="module 'decoder'"):
        stplug.load_adapter(wider, tmp_path / "a")


def test_corrupt_or_incomplete_folders_are_errors(tmp_path: Path) -> None:
    model = trained_model(TOYS["pluto"])
    planner = model.planner
    path = model.save_adapter(tmp_path / "a")
    with pytest.raises(stplug.AdapterFileError, match="not an adapter folder"):
        stplug.load_adapter(planner, tmp_path / "missing")
    weights = (path / WEIGHTS_NAME).read_bytes()
    (path / WEIGHTS_NAME).write_bytes(weights[:100])
    with pytest.raises(stplug.AdapterFileError, match="corrupt"):
        stplug.load_adapter(planner, path)
    (path / WEIGHTS_NAME).write_bytes(weights)
    (path / CONFIG_NAME).write_text("{not json")
    with pytest.raises(stplug.AdapterFileError, match="not valid JSON"):
        stplug.load_adapter(planner, path)


def test_missing_keys_are_named(tmp_path: Path) -> None:
    import hashlib

    from safetensors.torch import load_file, save_file

    model = trained_model(TOYS["pluto"])
    path = model.save_adapter(tmp_path / "a")
    state = load_file(str(path / WEIGHTS_NAME))
    dropped = sorted(state)[0]
    del state[dropped]
    save_file(state, str(path / WEIGHTS_NAME))
    config = json.loads((path / CONFIG_NAME).read_text())
    config["weights_sha256"] = hashlib.sha256((path / WEIGHTS_NAME).read_bytes()).hexdigest()
    config["config_sha256"] = stplug.adapter_files._config_digest(config)  # a consistent, deliberately edited folder
    (path / CONFIG_NAME).write_text(json.dumps(config))
    with pytest.raises(stplug.AdapterFileError, match=f"missing keys: \\['{dropped}'\\]"):
        stplug.load_adapter(model.unload(), path)


def test_saving_over_an_adapter_is_atomic(tmp_path: Path) -> None:
    model = trained_model(TOYS["pluto"])
    path = model.save_adapter(tmp_path / "a")
    before = (path / WEIGHTS_NAME).read_bytes()
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_folder(path, {CONFIG_NAME, WEIGHTS_NAME}) as tmp:
            (tmp / WEIGHTS_NAME).write_bytes(b"partial")
            raise RuntimeError("disk full")
    assert (path / WEIGHTS_NAME).read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]  # no temporary folder left behind
    randomise_adapter(model, seed=5)
    model.save_adapter(path)
    assert (path / WEIGHTS_NAME).read_bytes() != before


def test_refuses_to_replace_a_folder_with_other_files(tmp_path: Path) -> None:
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "notes.txt").write_text("precious")
    with pytest.raises(FileExistsError, match="holds other files"):
        trained_model(TOYS["single"]).save_adapter(tmp_path / "results")
    assert (tmp_path / "results" / "notes.txt").read_text() == "precious"


def test_a_crash_between_the_two_renames_is_rolled_back_and_the_error_raised(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    from stplug.utils import atomic

    model = trained_model(TOYS["pluto"])
    path = model.save_adapter(tmp_path / "a")
    before = (path / WEIGHTS_NAME).read_bytes()
    real_rename = os.rename
    calls = {"n": 0}

    def failing_second_rename(src: object, dst: object) -> None:
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("injected failure between the renames")
        real_rename(src, dst)

    monkeypatch.setattr(atomic.os, "rename", failing_second_rename)
    randomise_adapter(model, seed=3)
    with pytest.raises(OSError, match="injected"):
        model.save_adapter(path)
    monkeypatch.setattr(atomic.os, "rename", real_rename)
    assert (path / WEIGHTS_NAME).read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]


def _killed_mid_swap(tmp_path: Path, finished_tmp: bool) -> tuple[stplug.STModel, Path, bytes, bytes]:
    """The state a save killed (SIGKILL) between its two renames leaves: no folder, an old copy, maybe the new one."""
    model = trained_model(TOYS["pluto"])
    path = model.save_adapter(tmp_path / "a")
    old_weights = (path / WEIGHTS_NAME).read_bytes()
    randomise_adapter(model, seed=4)
    staged = model.save_adapter(tmp_path / "staged")
    new_weights = (staged / WEIGHTS_NAME).read_bytes()
    path.rename(tmp_path / ".a.old-deadbeef")
    if finished_tmp:
        staged.rename(tmp_path / ".a.tmp-999999999-deadbeef")  # a pid that no process has
    else:
        import shutil

        shutil.rmtree(staged)
    for stale in range(3):  # temporaries of other killed saves
        (tmp_path / f".a.tmp-99999999{stale}-0000000{stale}").mkdir()
    return model, path, old_weights, new_weights


@pytest.mark.parametrize("finished_tmp", [False, True])
def test_loading_after_a_killed_save_recovers_the_folder(tmp_path: Path, finished_tmp: bool) -> None:
    model, path, old_weights, new_weights = _killed_mid_swap(tmp_path, finished_tmp)
    with pytest.warns(stplug.adapter_files.AdapterFileWarning, match="finished" if finished_tmp else "restored"):
        planner = TOYS["pluto"].build(TINY)
        planner.load_state_dict(model.planner.state_dict())  # the weights it was saved from: no weights warning
        stplug.load_adapter(planner, path)
    assert (path / WEIGHTS_NAME).read_bytes() == (new_weights if finished_tmp else old_weights)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]  # every stale temporary and old copy is gone


def test_saving_after_a_killed_save_recovers_then_replaces(tmp_path: Path) -> None:
    model, path, old_weights, _ = _killed_mid_swap(tmp_path, finished_tmp=False)
    model.save_adapter(path)
    assert (path / WEIGHTS_NAME).read_bytes() != old_weights
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]


def test_a_temporary_of_a_running_save_is_left_alone(tmp_path: Path) -> None:
    import os

    model = trained_model(TOYS["pluto"])
    running = tmp_path / f".a.tmp-{os.getppid()}-cafecafe"  # the parent process is alive
    running.mkdir()
    model.save_adapter(tmp_path / "a")
    assert running.is_dir()


def test_an_edited_config_is_caught_by_its_checksum(tmp_path: Path) -> None:
    model = trained_model(TOYS["pluto"], stplug.STConfig(heads=4))
    path = model.save_adapter(tmp_path / "a")
    data = json.loads((path / CONFIG_NAME).read_text())
    data["config"]["heads"] = 8
    (path / CONFIG_NAME).write_text(json.dumps(data))
    with pytest.raises(stplug.AdapterFileError, match="was edited or is corrupt"):
        stplug.load_adapter(TOYS["pluto"].build(TINY), path)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("fingerprint", "abc", "fingerprint is str, expected dict"),
        ("weights_sha256", None, "weights_sha256 is None, expected 64 hex digits"),
        ("config", [1, 2], "config is list, expected dict"),
        ("tap", 3, "tap is int, expected dict"),
    ],
)
def test_malformed_config_fields_are_adapter_file_errors(
    tmp_path: Path, field: str, value: object, message: str
) -> None:
    model = trained_model(TOYS["pluto"])
    path = model.save_adapter(tmp_path / "a")
    data = json.loads((path / CONFIG_NAME).read_text())
    data[field] = value
    (path / CONFIG_NAME).write_text(json.dumps(data))
    with pytest.raises(stplug.AdapterFileError, match=f"malformed: .*{message}"):
        stplug.load_adapter(TOYS["pluto"].build(TINY), path)


def test_fingerprint_error_names_the_first_parameter_whose_shape_differs(tmp_path: Path) -> None:
    model = trained_model(TOYS["pluto"])
    model.save_adapter(tmp_path / "a")
    wider = TOYS["pluto"].build(ToySize(d=32))
    with pytest.raises(
        stplug.AdapterFileError,
        match=r"module 'decoder': parameter 'blocks.0.cross_attention.in_proj_bias' "
        r"has shape \(48,\) in the adapter's planner, \(96,\) here",
    ):
        stplug.load_adapter(wider, tmp_path / "a")


def test_an_adapter_on_other_frozen_weights_of_the_same_shapes_warns(tmp_path: Path) -> None:
    toy = TOYS["pluto"]
    model = trained_model(toy)
    model.save_adapter(tmp_path / "a")
    data = json.loads((tmp_path / "a" / CONFIG_NAME).read_text())
    same = toy.build(TINY).eval()
    same.load_state_dict(model.planner.state_dict())
    assert data["fingerprint"]["planner_sha256"] == stplug.adapter_files.frozen_weights_digest(same)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the weights it was fine-tuned on: no warning
        stplug.load_adapter(same, tmp_path / "a")
    other = toy.build(TINY).eval()
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.01)
    digest = stplug.adapter_files.frozen_weights_digest(other)
    with pytest.warns(
        stplug.PlannerWeightsWarning,
        match=rf"frozen weights \(sha256 {digest[:12]}\.\.\.\) are not the ones "
        rf"the adapter was fine-tuned on \(sha256 {data['fingerprint']['planner_sha256'][:12]}",
    ):
        loaded = stplug.load_adapter(other, tmp_path / "a")
    assert loaded.adapter_state_dict().keys() == model.adapter_state_dict().keys()  # it still loads


def test_the_weights_digest_leaves_out_train_modules_and_sees_one_changed_value(tmp_path: Path) -> None:
    toy = TOYS["pluto"]
    model = trained_model(toy, stplug.STConfig(train_modules=("trajectory_head",)))
    planner = model.planner
    digest = stplug.adapter_files.frozen_weights_digest(planner, ("trajectory_head",))
    with torch.no_grad():
        next(planner.trajectory_head.parameters()).add_(1.0)  # the adapter runs its own copy of this module
    assert stplug.adapter_files.frozen_weights_digest(planner, ("trajectory_head",)) == digest
    model.save_adapter(tmp_path / "a")
    fresh = toy.build(TINY).eval()
    fresh.load_state_dict(planner.state_dict())
    with torch.no_grad():
        next(fresh.trajectory_head.parameters()).sub_(1.0)  # the head as it was before fine-tuning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stplug.load_adapter(fresh, tmp_path / "a")
    name, value = next((n, v) for n, v in planner.state_dict().items() if not n.startswith("trajectory_head"))
    changed = {
        **planner.state_dict(),
        name: value.clone().view(-1).index_fill_(0, torch.tensor([0]), 7.0).view_as(value),
    }
    fresh.load_state_dict(changed)
    assert stplug.adapter_files.frozen_weights_digest(fresh, ("trajectory_head",)) != digest


def test_a_file_written_before_the_weights_digest_loads_without_a_warning(tmp_path: Path) -> None:
    model = trained_model(TOYS["pluto"])
    path = model.save_adapter(tmp_path / "a")
    data = json.loads((path / CONFIG_NAME).read_text())
    del data["fingerprint"]["planner_sha256"]
    data["config_sha256"] = stplug.adapter_files._config_digest(data)
    (path / CONFIG_NAME).write_text(json.dumps(data))
    other = TOYS["pluto"].build(TINY).eval()
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stplug.load_adapter(other, path)


def test_the_weights_digest_reads_zero_dim_buffers() -> None:
    norm = torch.nn.BatchNorm1d(3)  # num_batches_tracked: a 0-dim int64 buffer
    digest = stplug.adapter_files.frozen_weights_digest(norm)
    norm.num_batches_tracked += 1
    assert stplug.adapter_files.frozen_weights_digest(norm) != digest


def test_a_file_with_the_earlier_digest_scheme_on_the_same_weights_loads_without_a_warning(tmp_path: Path) -> None:
    """Files written between the digest's introduction and its move to update_digest recorded the earlier
    scheme: the same weights load silently, other weights still warn."""
    toy = TOYS["pluto"]
    model = trained_model(toy, stplug.STConfig(train_modules=("trajectory_head",)))
    path = model.save_adapter(tmp_path / "a")
    data = json.loads((path / CONFIG_NAME).read_text())
    legacy = stplug.adapter_files.legacy_frozen_weights_digest(model.planner, ("trajectory_head",))
    assert legacy != data["fingerprint"]["planner_sha256"]  # two schemes: the check must know both
    data["fingerprint"]["planner_sha256"] = legacy
    data["config_sha256"] = stplug.adapter_files._config_digest(data)
    (path / CONFIG_NAME).write_text(json.dumps(data))
    same = toy.build(TINY).eval()
    same.load_state_dict(model.planner.state_dict())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stplug.load_adapter(same, path)
    other = toy.build(TINY).eval()
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.01)
    with pytest.warns(stplug.PlannerWeightsWarning, match=rf"fine-tuned on \(sha256 {legacy[:12]}"):
        stplug.load_adapter(other, path)


def test_an_adapter_for_another_planner_class_is_an_adapter_file_error_naming_both(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import stplug
    from stplug.recipes.backbone import get_backbone

    pgp, pluto = get_backbone("pgp"), get_backbone("pluto")
    stplug.attach(pgp.load(pgp.weights)).save_adapter(tmp_path / "pgp")
    planner = pluto.load(pluto.weights)
    with pytest.raises(stplug.AdapterFileError, match="was made for PGPPlanner, not PlutoPlanner"):
        stplug.load_adapter(planner, tmp_path / "pgp")
    stplug.attach(planner)  # nothing was left attached to the planner


READER = """
import sys, warnings
import stplug
from stplug.toys import TINY, TOYS

warnings.simplefilter("ignore")
toy = TOYS["pluto"]
planner = toy.build(TINY)
failures = 0
for _ in range(int(sys.argv[2])):
    try:
        stplug.load_adapter(planner, sys.argv[1]).unload()
    except Exception as err:
        failures += 1
        print(type(err).__name__, err, file=sys.stderr)
print(failures)
"""


def test_a_reader_sees_the_old_or_the_new_folder_whole_while_another_process_saves(tmp_path: Path) -> None:
    """One process saves an adapter over and over while another loads it: every load succeeds."""
    import subprocess
    import sys

    torch.manual_seed(0)
    toy = TOYS["pluto"]
    model = stplug.attach(toy.build(TINY), toy.tap(TINY))
    folder = model.save_adapter(tmp_path / "adapter")
    script = tmp_path / "reader.py"
    script.write_text(READER)
    reader = subprocess.Popen([sys.executable, str(script), str(folder), "300"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)  # fmt: skip
    saves = 0
    while reader.poll() is None:
        with torch.no_grad():
            next(iter(model.adapter.parameters())).add_(1e-3)
        model.save_adapter(folder)
        saves += 1
    out, err = reader.communicate()
    assert saves > 10, "the saves did not overlap the reads"
    assert out.strip() == "0", err[-2000:]


def test_saving_through_a_symlink_keeps_the_link_and_updates_its_target(tmp_path: Path) -> None:
    torch.manual_seed(0)
    toy = TOYS["pluto"]
    model = stplug.attach(toy.build(TINY), toy.tap(TINY))
    target = model.save_adapter(tmp_path / "v1")
    link = tmp_path / "current"
    link.symlink_to(target, target_is_directory=True)
    with torch.no_grad():
        next(iter(model.adapter.parameters())).add_(1.0)
    model.save_adapter(link)
    assert link.is_symlink() and link.resolve() == target.resolve()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["current", "v1"]  # no stale copy left beside either
    saved = stplug.adapter_files.read_adapter(target).state
    assert all(torch.equal(saved[k], v) for k, v in model.adapter_state_dict().items())


def test_a_cache_root_that_is_a_file_is_named_in_one_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from stplug.utils import cache_dir

    (tmp_path / "afile").write_text("x")
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "afile"))
    with pytest.raises(OSError, match=rf"cannot be made \({tmp_path}/afile is a file\); set STPLUG_CACHE to a folder"):
        cache_dir("logs", "v1")


def test_a_progress_line_before_its_first_step_has_no_nan() -> None:
    import io

    from stplug.utils import Progress

    stream = io.StringIO()
    with Progress(3, "logs", stream=stream):
        pass
    assert "nan" not in stream.getvalue() and "eta ?" in stream.getvalue()
