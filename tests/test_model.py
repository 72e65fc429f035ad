"""Properties of the causal transformer: causality, masking, the mask token, padding, configs, the model card."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from ntp_lite.config import ConfigError, config_hash
from ntp_lite.model import ModelConfig, ModelError, NTPTransformer, masked_mse, parameter_count, size_table
from ntp_lite.train import TrainConfig

LAYOUTS = [("concat", "aligned"), ("separate", "aligned"), ("separate", "nonaligned")]
CARD = Path(__file__).resolve().parents[1] / "data_cards" / "model_card.md"


pytestmark = pytest.mark.usefixtures("one_thread")


def _inputs(cfg: ModelConfig, B: int = 3, T: int | None = None, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    T = T or cfg.context
    obs = torch.randn(B, T, cfg.obs_dim, generator=g)
    act = torch.randn(B, T, cfg.action_dim, generator=g)
    has = torch.rand(B, T, generator=g) > 0.3
    return obs, act, has


@pytest.mark.parametrize("layout,alignment", LAYOUTS)
def test_perturbing_step_t_plus_1_leaves_outputs_up_to_t_unchanged(layout, alignment):
    torch.manual_seed(0)
    cfg = ModelConfig.tiny().replace(token_layout=layout, alignment=alignment)
    model = NTPTransformer(cfg).eval()
    obs, act, has = _inputs(cfg)
    pred, _ = model(obs, act, has)
    tps = cfg.tokens_per_step
    for t in range(cfg.context - 1):
        o2, a2, h2 = obs.clone(), act.clone(), has.clone()
        o2[:, t + 1:] += 10 * torch.randn_like(o2[:, t + 1:])
        a2[:, t + 1:] += 10.0
        h2[:, t + 1:] = ~h2[:, t + 1:]
        pred2, _ = model(o2, a2, h2)
        n = (t + 1) * tps
        assert torch.equal(pred[:, :n], pred2[:, :n]), f"step {t} saw the future"
        assert not torch.allclose(pred[:, n:], pred2[:, n:]), "perturbation had no effect at all"


def test_masked_positions_contribute_zero_loss_and_gradient():
    torch.manual_seed(0)
    pred = torch.randn(2, 5, 7, requires_grad=True)
    targets = torch.randn(2, 5, 7)
    mask = torch.rand(2, 5, 7) > 0.5
    loss = masked_mse(pred, targets, mask)
    wild = targets.clone()
    wild[~mask] = float("nan")  # whatever sits under the mask cannot leak in
    loss_wild = masked_mse(pred, wild, mask)
    assert torch.equal(loss, loss_wild)
    loss_wild.backward()
    assert torch.all(pred.grad[~mask] == 0) and torch.all(pred.grad[mask] != 0)
    expected = ((pred - targets)[mask] ** 2).mean()
    torch.testing.assert_close(loss, expected)


@pytest.mark.parametrize("layout", ["concat", "separate"])
def test_the_model_sees_the_mask_token_where_actions_are_missing(layout):
    torch.manual_seed(0)
    cfg = ModelConfig.tiny().replace(token_layout=layout)
    model = NTPTransformer(cfg).eval()
    obs, act, has = _inputs(cfg)
    valid = torch.ones_like(has)
    x, _ = model.embed(obs, act, has, valid)
    junk = torch.where(has.unsqueeze(-1), act, act + 100.0)  # change only the missing actions
    x2, _ = model.embed(obs, junk, has, valid)
    assert torch.equal(x, x2)
    # where has is false the token is built from [M]: replace by hand and compare
    filled = torch.where(has.unsqueeze(-1), model.bn_act(act, has), model.mask_token)
    o = model.bn_obs(obs, valid)
    if layout == "concat":
        ref = model.proj_in(torch.cat([o, filled], -1))
    else:
        ref = torch.stack([model.proj_obs(o), model.proj_act(filled)], 2).flatten(1, 2)
    torch.testing.assert_close(x, ref)
    # the mask token gets a gradient only through steps where actions are missing
    model.train()
    pred, _ = model(obs, act, torch.ones_like(has))
    pred.sum().backward()
    assert model.mask_token.grad is None or torch.all(model.mask_token.grad == 0)


@pytest.mark.parametrize("layout,alignment", LAYOUTS)
def test_left_padded_window_equals_the_shorter_window(layout, alignment):
    torch.manual_seed(0)
    cfg = ModelConfig.tiny().replace(token_layout=layout, alignment=alignment)
    model = NTPTransformer(cfg).eval()
    obs, act, has = _inputs(cfg, B=1)
    pad = 3
    valid = torch.ones_like(has)
    valid[:, :pad] = False
    noisy = obs.clone()
    noisy[:, :pad] = 99.0  # padding content is never attended to
    pred_pad, _ = model(noisy, act, has, valid)
    pred_short, _ = model(obs[:, pad:], act[:, pad:], has[:, pad:])
    tps = cfg.tokens_per_step
    torch.testing.assert_close(pred_pad[:, pad * tps:], pred_short, atol=1e-5, rtol=1e-5)


def test_batchnorm_statistics_ignore_padding_and_missing_actions():
    torch.manual_seed(0)
    cfg = ModelConfig.tiny()
    model = NTPTransformer(cfg).train()
    obs, act, has = _inputs(cfg, B=4)
    valid = torch.ones_like(has)
    valid[:, :2] = False
    obs2, act2 = obs.clone(), act.clone()
    obs2[~valid] = 1e3
    act2[~(has & valid)] = -1e3
    p1, _ = model(obs, act, has, valid)
    p2, _ = model(obs2, act2, has, valid)
    torch.testing.assert_close(p1[valid], p2[valid])


def test_unknown_variant_names_and_bad_sizes_are_clear_errors():
    with pytest.raises(ConfigError, match="token_layout.*'interleaved'"):
        ModelConfig(token_layout="interleaved")
    with pytest.raises(ConfigError, match="alignment"):
        ModelConfig(alignment="sideways")
    with pytest.raises(ConfigError, match="loss.*'l1'"):
        ModelConfig(loss="l1")
    with pytest.raises(ConfigError, match="nonaligned"):
        ModelConfig(alignment="nonaligned")  # needs separate tokens
    with pytest.raises(ConfigError, match="d_model"):
        ModelConfig(d_model=100, n_head=3)
    with pytest.raises(ConfigError, match="size"):
        ModelConfig.sized("huge")
    model = NTPTransformer(ModelConfig.tiny())
    obs = torch.zeros(1, 4, 48)
    with pytest.raises(ModelError, match="observation dim 49"):
        model(obs, torch.zeros(1, 4, 20), torch.ones(1, 4, dtype=torch.bool))


def test_paper_sizes_grow_and_default_is_medium():
    rows = {r["size"]: r for r in size_table()}
    assert rows["small"]["params"] < rows["medium"]["params"] < rows["large"]["params"]
    assert 0.9e6 < rows["small"]["params"] < 1.2e6  # paper: 1M
    assert 1.6e6 < rows["medium"]["params"] < 2.2e6  # paper: 2M
    assert parameter_count(ModelConfig.paper()) == rows["medium"]["params"]
    d, p = ModelConfig.default(), ModelConfig.paper()
    assert (p.d_model, p.n_layer, p.n_head, p.context) == (192, 4, 4, 16)  # the paper's model
    assert (d.d_model, d.n_layer, d.n_head, d.context) == (192, 4, 4, 32)  # the kit's default: context 32
    assert parameter_count(d) == rows["medium"]["params"] + 16 * d.d_model  # 16 more learned positions


def _front_matter(path: Path) -> dict:
    text = path.read_text()
    assert text.startswith("---\n"), f"{path}: no YAML front matter"
    return yaml.safe_load(text.split("---\n", 2)[1])


def test_model_card_front_matter_matches_the_built_model():
    card = _front_matter(CARD)
    cfg = ModelConfig.default()
    arch = card["architecture"]
    for key in ("d_model", "n_layer", "n_head", "context", "mlp_ratio", "token_layout", "alignment", "loss"):
        assert arch[key] == getattr(cfg, key), key
    assert card["inputs"]["observation_dim"] == cfg.obs_dim and card["inputs"]["action_dim"] == cfg.action_dim
    assert card["outputs"]["per_token"] == cfg.obs_dim + cfg.action_dim
    assert card["parameters"]["default"] == parameter_count(cfg)
    assert card["parameters"]["tiny"] == parameter_count(ModelConfig.tiny())
    for row in size_table():
        assert card["parameters"]["sizes"][row["size"]] == row["params"], row["size"]
    assert card["licence"]
    assert card["config_hash"] == config_hash(TrainConfig.default())


@pytest.mark.parametrize("layout,alignment", LAYOUTS)
def test_inference_weights_and_last_only_give_the_full_forward_outputs(layout, alignment):
    """The policy's fast path (contiguous weight copies, last token only) computes what forward computes."""
    torch.manual_seed(0)
    cfg = ModelConfig.tiny().replace(token_layout=layout, alignment=alignment)
    model = NTPTransformer(cfg).eval()
    obs, act, has = _inputs(cfg)
    valid = torch.ones_like(has)
    valid[0, :2] = False  # one padded window in the batch
    with torch.no_grad():
        pred, _ = model(obs, act, has, valid)
        x, token_valid = model.embed(obs, act, has, valid)
        x = x + model.pos_emb(model.positions(token_valid))
        attend = model.attend_mask(token_valid)
        frozen = model.inference_weights()
        full = model.run_blocks(x, attend, weights=frozen)
        last = model.run_blocks(x, attend, last_only=True, weights=frozen)
    torch.testing.assert_close(full, pred, atol=1e-5, rtol=1e-5)
    assert last.shape == (3, 1, cfg.token_dim)
    torch.testing.assert_close(last[:, 0], pred[:, -1], atol=1e-5, rtol=1e-5)
    assert all(w.is_contiguous() for blk in frozen[0] for w in blk)


def test_batchnorm_affine_is_the_eval_transform_and_embed_accepts_it():
    torch.manual_seed(0)
    cfg = ModelConfig.tiny()
    model = NTPTransformer(cfg)
    with torch.no_grad():
        model.bn_obs.running_mean.normal_()
        model.bn_obs.running_var.uniform_(0.5, 2.0)
        model.bn_obs.weight.uniform_(0.5, 1.5)
    model.eval()
    obs, act, has = _inputs(cfg)
    valid = torch.ones_like(has)
    so, to = model.bn_obs.affine()
    sa, ta = model.bn_act.affine()
    torch.testing.assert_close(obs * so + to, model.bn_obs(obs, valid), atol=1e-6, rtol=1e-6)
    with torch.no_grad():
        ref, _ = model.embed(obs, act, has, valid)
        x, _ = model.embed(obs * so + to, act * sa + ta, has, valid, batchnormed=True)
        all_real, _ = model.embed(obs, act, None, valid)  # prev_has None: every ā is real
        all_real_ref, _ = model.embed(obs, act, torch.ones_like(has), valid)
    torch.testing.assert_close(x, ref, atol=1e-6, rtol=1e-6)
    assert torch.equal(all_real, all_real_ref)


def test_model_card_shipped_block_matches_the_shipped_weights():
    import json

    from ntp_lite.policy import PRETRAINED_RECORD, PRETRAINED_WEIGHTS, StudentPolicy, load_checkpoint

    shipped = _front_matter(CARD)["shipped"]
    assert PRETRAINED_WEIGHTS.stat().st_size < 10 * 2**20
    _, _, meta = load_checkpoint(PRETRAINED_WEIGHTS)
    record = json.loads(PRETRAINED_RECORD.read_text())
    assert shipped["checkpoint_config_hash"] == meta["config_hash"] == record["config_hash"]
    for k, v in shipped["model"].items():
        assert meta["model_config"][k] == v, k
    for k, v in shipped["train"].items():
        assert meta["train_config"][k] == v, k
    assert shipped["data_episodes"] == sum(d["episodes"] for d in meta["data"])
    assert shipped["selected_step"] == meta["step"] == record["step"]  # the weights selection chose, not the last
    m = record["measured"]
    assert shipped["measured"]["episodes"] == m["episodes"] and shipped["measured"]["falls"] == m["falls"]
    assert shipped["measured"]["tracking_error_mean"] == pytest.approx(m["tracking_error_mean"], abs=5e-4)
    assert shipped["measured"]["tracking_error_ci95"] == pytest.approx(m["tracking_error_ci95"], abs=5e-4)
    policy = StudentPolicy.pretrained()
    policy.reset(1)
    assert policy.act(np.zeros((1, 49), np.float32)).shape == (1, 20)


def test_the_binned_head_two_hot_targets_and_expected_values():
    """The binned head (opt-in): the two-hot target's expected bin centre is the target; its cross-entropy is
    lowest at logits that put the two-hot weights on those bins; masked elements cost nothing; the model reads out
    expected values of the shapes a regression head gives; a regression config's hash is unchanged."""
    from ntp_lite.model import masked_two_hot_ce

    cfg = ModelConfig.tiny().replace(head="binned", bins=9, bin_range=2.0)
    assert config_hash(ModelConfig.tiny()) == config_hash(ModelConfig.tiny().replace(head="regression"))
    assert config_hash(cfg) != config_hash(ModelConfig.tiny())
    centres = torch.linspace(-2.0, 2.0, 9)
    targets = torch.tensor([[-2.0, -0.3, 0.0, 1.7, 2.0]])
    mask = torch.ones_like(targets, dtype=torch.bool)
    two_hot = torch.zeros(1, 5, 9)
    for j, t in enumerate(targets[0]):
        u = (t + 2.0) / 4.0 * 8
        lo = min(int(u), 7)
        two_hot[0, j, lo], two_hot[0, j, lo + 1] = 1 - (u - lo), u - lo
    torch.testing.assert_close(two_hot @ centres, targets)
    best = masked_two_hot_ce(torch.log(two_hot + 1e-9), targets, mask, 2.0)
    worse = masked_two_hot_ce(torch.zeros(1, 5, 9), targets, mask, 2.0)
    assert (best < worse).all()
    none = masked_two_hot_ce(torch.full((1, 5, 9), float("nan")), targets * float("nan"), ~mask, 2.0)
    assert torch.equal(none, torch.zeros(1, 5))
    torch.manual_seed(0)
    model = NTPTransformer(cfg).eval()
    obs, act, has = _inputs(cfg)
    pred, _ = model(obs, act, has)
    logits, _ = model(obs, act, has, logits=True)
    assert pred.shape == (3, cfg.context, cfg.token_dim) and logits.shape == (*pred.shape, 9)
    torch.testing.assert_close(pred, torch.softmax(logits, -1) @ centres)
    torch.testing.assert_close(model.expected(logits), pred)
    assert parameter_count(cfg) > parameter_count(ModelConfig.tiny())


def test_a_binned_student_trains_and_acts(tmp_path):
    from ntp_lite.dataset import write_dataset
    from ntp_lite.policy import StudentPolicy
    from ntp_lite.tokens import toy_gait_episodes
    from ntp_lite.train import train

    root = write_dataset(tmp_path / "toy", toy_gait_episodes(6, 60, seed=1), config={"generator": "toy"})
    cfg = TrainConfig.tiny().replace(model=ModelConfig.tiny().replace(head="binned", bins=21), steps=40)
    res = train(cfg, [root], tmp_path / "run", progress=False)
    losses = np.loadtxt(res.log, delimiter=",", skiprows=1, usecols=3)
    assert losses[-1] < losses[0] and np.isfinite(res.val_prediction_error)
    policy = StudentPolicy.from_checkpoint(res.checkpoint)
    policy.reset(2)
    obs = np.stack([e.obs[:5] for e in toy_gait_episodes(2, 60, seed=5)], axis=1)  # (5 steps, 2 streams, m)
    actions = np.stack([policy.act(o) for o in obs])
    assert actions.shape == (5, 2, cfg.model.action_dim) and np.isfinite(actions).all()
    # the cached policy computes what the full forward pass on the same window computes (the policy's own check)
    uncached = StudentPolicy.from_checkpoint(res.checkpoint, cache=False)
    uncached.reset(2)
    np.testing.assert_allclose(np.stack([uncached.act(o) for o in obs]), actions, atol=1e-4)
