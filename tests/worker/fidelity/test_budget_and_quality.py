"""--max-bytes is honoured exactly; --target-flip stops training; every manifest carries its quality report."""
import numpy as np
import pytest
import trimesh

from nbvh.client.bundle import read_bundle
from nbvh.worker.engine.budget import fit_to_budget, predicted_bytes
from nbvh.worker.engine.config import preset
from nbvh.worker.engine.pipeline import compress_asset


@pytest.fixture(scope="module")
def asset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("asset")
    mesh = trimesh.util.concatenate([trimesh.creation.icosphere(3),
                                     trimesh.creation.box((0.8, 0.8, 0.8)).apply_translation((1.6, 0, 0))])
    path = folder / "shapes.ply"
    mesh.export(path)
    return path


def test_budget_prefers_the_largest_table_that_keeps_the_nodes():
    config = preset("fast")
    choice = fit_to_budget(config, 1_250_000)
    assert choice.config.model.grid.log2_table_size == 14 and choice.config.cut.target_nodes == 1243
    assert choice.predicted_bytes <= 1_250_000
    assert config.model.grid.log2_table_size == 14  # the input config is not modified
    big = fit_to_budget(config, 40_000_000).config
    assert big.model.grid.log2_table_size == 20
    tiny = fit_to_budget(config, 70_000).config
    assert tiny.model.grid.log2_table_size == 8 and tiny.cut.target_nodes < 1243
    assert predicted_bytes(tiny, tiny.cut.target_nodes) <= 70_000
    with pytest.raises(ValueError, match="below the smallest possible bundle"):
        fit_to_budget(config, 1000)


@pytest.mark.slow
@pytest.mark.parametrize("max_bytes", [45_000, 120_000, 700_000])
def test_max_bytes_is_honoured(asset, tmp_path, max_bytes):
    config = preset("tiny")
    config.train.steps = 30
    config.targets.max_bytes = max_bytes
    result = compress_asset(asset, tmp_path / "b.nbvh", config)
    size = (tmp_path / "b.nbvh").stat().st_size
    assert size == result.bundle_bytes <= max_bytes
    assert size > 0.5 * max_bytes or result.config.model.grid.log2_table_size == 8  # the budget is used, not wasted
    assert read_bundle(tmp_path / "b.nbvh").manifest.quality.max_bytes == max_bytes


@pytest.mark.slow
def test_target_flip_stops_training_and_is_reported(asset, tmp_path):
    config = preset("tiny")
    config.train.steps = 2000
    config.targets.target_flip = 0.5  # easy: met at the first check
    config.targets.check_every = 100
    result = compress_asset(asset, tmp_path / "t.nbvh", config)
    manifest = read_bundle(tmp_path / "t.nbvh").manifest
    assert manifest.quality.stopped_by == "target_flip" and manifest.quality.flip <= 0.5
    assert manifest.training.steps == result.flip_checks[0][0] < 2000
    unreachable = preset("tiny")
    unreachable.train.steps = 120
    unreachable.targets.target_flip = 1e-9
    unreachable.targets.check_every = 50
    compress_asset(asset, tmp_path / "u.nbvh", unreachable)
    q = read_bundle(tmp_path / "u.nbvh").manifest.quality
    assert q.stopped_by == "max_steps" and q.flip > 1e-9 and q.views == 3
