"""--max-bytes is honoured exactly; --target-flip stops training; every manifest carries its quality report."""

import copy

import pytest
import trimesh

from nbvh.client.bundle import read_bundle
from nbvh.worker.engine.budget import QualityModel, fit_to_budget, predicted_bytes
from nbvh.worker.engine.config import preset
from nbvh.worker.engine.pipeline import compress_asset


@pytest.fixture(scope="module")
def asset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("asset")
    # 20k triangles: a full BVH of 40k nodes, so even the largest budget below is spent on nodes, not capped.
    mesh = trimesh.util.concatenate(
        [trimesh.creation.icosphere(5), trimesh.creation.box((0.8, 0.8, 0.8)).apply_translation((1.6, 0, 0))]
    )
    path = folder / "shapes.ply"
    mesh.export(path)
    return path


def with_precision(name: str, precision: str):
    """The preset with fp16 weights and chord normals (the model of format 1.0) or int8 weights and point
    normals (1.2)."""
    config = preset(name)
    config.model.grid_precision = config.model.mlp_precision = precision
    config.model.point_normals = precision == "int8"
    return config


@pytest.mark.parametrize("precision", ["fp16", "int8"])
def test_budget_is_never_exceeded_and_is_spent(precision):
    config = with_precision("fast", precision)
    for budget in [70_000, 110_000, 333_333, 1_250_000, 1_300_000, 4_000_000, 40_000_000]:
        choice = fit_to_budget(config, budget, full_bvh_nodes=400_001)
        chosen = choice.config
        assert predicted_bytes(chosen, chosen.cut.target_nodes) == choice.predicted_bytes <= budget
        # The reserve for header, graph and manifest is about 11 kB: below 100 kB it is a visible share.
        assert choice.predicted_bytes >= (0.97 if budget >= 100_000 else 0.85) * budget, choice.reason
        assert chosen.cut.target_nodes % 2 == 1  # a binary cut
        # Every table size that fits gets the most nodes its bytes pay for, and the choice is the best of them.
        model = QualityModel()
        for c in choice.candidates:
            assert c.predicted_bytes <= budget
            probe = copy.deepcopy(config)
            probe.model.grid.log2_table_size, probe.cut.target_nodes = c.log2_table, 400_001
            assert c.nodes == 400_001 or predicted_bytes(probe, c.nodes + 2) > budget
        best = max(choice.candidates, key=lambda c: model.score(c.log2_table, c.nodes))
        assert (chosen.model.grid.log2_table_size, chosen.cut.target_nodes) == (best.log2_table, best.nodes)
    assert config.model.grid.log2_table_size == 14 and config.cut.target_nodes == 1243  # input not modified
    with pytest.raises(ValueError, match="below the smallest possible bundle"):
        fit_to_budget(config, 1000)


def test_int8_weights_buy_a_table_twice_as_large():
    for budget in (124_000, 1_300_000, 8_000_000):
        fp16 = fit_to_budget(with_precision("fast", "fp16"), budget, full_bvh_nodes=400_001).candidates
        int8 = fit_to_budget(with_precision("fast", "int8"), budget, full_bvh_nodes=400_001).candidates
        by_table = {c.log2_table: c for c in fp16}
        for c in int8:  # at every table size the int8 bundle pays for more nodes, or the same table one size up
            if c.log2_table in by_table:
                assert c.nodes >= by_table[c.log2_table].nodes
        assert max(c.log2_table for c in int8) == max(c.log2_table for c in fp16) + 1


def test_budget_search_trades_table_for_nodes():
    config = preset("fast")
    # The fast preset's own 1,243 nodes at 2^14 leave 30 % of 1.3 MB unused; the search spends it on nodes.
    choice = fit_to_budget(config, 1_300_000, full_bvh_nodes=400_001)
    assert choice.config.cut.target_nodes > 1243 * 4
    assert "1,300,000" in choice.reason and "runner-up" in choice.reason
    # More bytes never choose a smaller table or a worse prediction.
    picks = [fit_to_budget(config, b, full_bvh_nodes=400_001).candidates[0] for b in (2e5, 5e5, 1e6, 2e6, 8e6)]
    assert [p.log2_table for p in picks] == sorted(p.log2_table for p in picks)
    assert [p.score for p in picks] == sorted(p.score for p in picks)


def test_budget_caps_nodes_at_the_full_bvh_and_then_grows_the_table():
    config = preset("fast")
    small_asset = fit_to_budget(config, 2_000_000, full_bvh_nodes=2_001)
    assert small_asset.config.cut.target_nodes == 2_001 and "every node of the full BVH" in small_asset.reason
    assert (
        small_asset.config.model.grid.log2_table_size
        >= fit_to_budget(config, 2_000_000, full_bvh_nodes=400_001).config.model.grid.log2_table_size
    )
    even = fit_to_budget(config, 2_000_000, full_bvh_nodes=2_000)
    assert even.config.cut.target_nodes == 1_999


def test_quality_model_prefers_more_of_either():
    model = QualityModel()
    assert model.score(15, 1243) > model.score(14, 1243)
    assert model.score(14, 2485) > model.score(14, 1243)
    # Past saturation, a doubling of nodes is worth less than below it.
    below = model.score(14, 10903) - model.score(14, 5451)
    beyond = model.score(14, 21807) - model.score(14, 10903)
    assert 0 < beyond < below


@pytest.mark.slow
@pytest.mark.parametrize(
    "max_bytes,precision",
    [
        (45_000, "fp16"),
        (120_000, "fp16"),
        (700_000, "fp16"),
        (1_300_000, "fp16"),
        (45_000, "int8"),
        (700_000, "int8"),
        (60_000, "int8-points"),
        (124_000, "int8-points"),
    ],
)
def test_max_bytes_is_honoured(asset, tmp_path, max_bytes, precision):
    """Every bundle configuration the presets use, the point-normal MLP's second grid subgraph included (its ONNX
    graph once made a 124 kB budget come out 2,976 B over)."""
    config = preset("tiny")
    config.train.steps = 30
    config.model.grid_precision = config.model.mlp_precision = precision.split("-")[0]
    config.model.point_normals = precision.endswith("points")
    config.targets.max_bytes = max_bytes
    result = compress_asset(asset, tmp_path / "b.nbvh", config)
    size = (tmp_path / "b.nbvh").stat().st_size
    assert size == result.bundle_bytes <= max_bytes
    assert size >= (0.97 if max_bytes >= 100_000 else 0.9) * max_bytes  # the budget is spent, not just respected
    assert result.cut_nodes == result.config.cut.target_nodes  # the cut reached the node count paid for
    bundle = read_bundle(tmp_path / "b.nbvh")
    quality = bundle.manifest.quality
    assert quality.max_bytes == max_bytes and f"{max_bytes:,} bytes" in quality.budget
    assert bundle.model.grid_dtype == (1 if precision == "fp16" else 2)
    assert bundle.model.point_normals == precision.endswith("points")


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
