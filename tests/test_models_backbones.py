"""Vision backbones: output shapes, DINOv2 safetensors loading, position interpolation."""

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.models import backbones as B


def _shape(module, hw, n=2):
    x = jax.ShapeDtypeStruct((n, hw, hw, 3), jnp.float32)
    variables = jax.eval_shape(module.init, jax.random.PRNGKey(0), x)
    return jax.eval_shape(module.apply, variables, x).shape


@pytest.mark.parametrize("hw", [32, 64, 224])
def test_resnet18_and_small_cnn_shapes(hw):
    assert _shape(B.ResNet18(), hw) == (2, hw // 32, hw // 32, 512)
    assert _shape(B.SmallCNN(), hw) == (2, hw // 8, hw // 8, 128)
    assert _shape(B.make_backbone("resnet18_s16"), hw) == (2, hw // 16, hw // 16, 512)


def test_resnet18_s16_takes_resnet18_weights_and_keeps_twice_the_grid():
    """The same parameter tree (a resnet18 checkpoint's weights fit it); at 64x64 a 4x4 grid
    where ResNet18 gives 2x2. Its numerics are pinned by the numpy policy's parity test."""
    rng = jax.random.key(0, impl="rbg")
    x = jnp.zeros((1, 64, 64, 3))
    full, s16 = B.make_backbone("resnet18"), B.make_backbone("resnet18_s16")
    variables = jax.eval_shape(full.init, rng, x)
    shapes = lambda tree: jax.tree_util.tree_map(lambda v: v.shape, tree)  # noqa: E731
    assert shapes(jax.eval_shape(s16.init, rng, x)) == shapes(variables)
    assert jax.eval_shape(s16.apply, variables, x).shape == (1, 4, 4, 512)
    assert jax.eval_shape(full.apply, variables, x).shape == (1, 2, 2, 512)


def test_resnet18_on_the_slices_max_pool_computes_the_same_forward_and_gradient():
    """The stem's max-pool path (models.pooling) changes no value: the forward is bit-identical
    and the parameter gradients agree to float32 rounding (a pixel's shares of overlapping
    windows are summed in another order)."""
    from jaxact.models.layers import speed_paths

    model = B.ResNet18()
    x = jax.random.normal(jax.random.PRNGKey(2), (2, 32, 32, 3))
    variables = jax.jit(model.init)(jax.random.key(0, impl="rbg"), x)
    # Non-zero final norms (their zero init makes every block the identity).
    variables = jax.tree_util.tree_map_with_path(
        lambda path, v: v + 0.5 if "norm2" in jax.tree_util.keystr(path) else v, variables)
    out = {}
    for path in ("reduce_window", "slices"):
        with speed_paths(max_pool=path):
            out[path] = jax.jit(jax.value_and_grad(
                lambda v: jnp.sum(model.apply(v, x) ** 2)))(variables)
    assert out["slices"][0] == out["reduce_window"][0]
    for a, b in zip(jax.tree_util.tree_leaves(out["slices"][1]),
                    jax.tree_util.tree_leaves(out["reduce_window"][1])):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * float(jnp.abs(b).max()))


@pytest.mark.parametrize("hw", [28, 224])
def test_vit_s14_shape(hw):
    assert _shape(B.DinoV2(), hw) == (2, hw // 14, hw // 14, 384)


def test_vit_rejects_sizes_not_divisible_by_the_patch():
    with pytest.raises(ValueError, match="divisible by 14"):
        _shape(B.DinoV2(), 32)


def test_resnet18_forward_is_finite_and_param_count_matches_torchvision():
    model = B.ResNet18()
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 32, 32, 3))
    # rbg init: threefry init of ~60 parameter shapes takes ~10x longer to compile on CPU.
    variables = jax.jit(model.init)(jax.random.key(0, impl="rbg"), x)
    y = jax.jit(model.apply)(variables, x)
    assert y.shape == (2, 1, 1, 512) and bool(jnp.isfinite(y).all())
    # torchvision resnet18 without its fc head: 11,176,512 params; GroupNorm has the same
    # (scale, bias) count as BatchNorm's affine params.
    n = sum(v.size for v in jax.tree_util.tree_leaves(variables))
    assert n == 11_176_512


# HF facebook/dinov2-small tensor shapes (PyTorch layouts), written by the test itself.
def _hf_shapes(depth=12, d=384, grid=37):
    shapes = {
        "embeddings.cls_token": (1, 1, d),
        "embeddings.mask_token": (1, d),
        "embeddings.position_embeddings": (1, 1 + grid * grid, d),
        "embeddings.patch_embeddings.projection.weight": (d, 3, 14, 14),
        "embeddings.patch_embeddings.projection.bias": (d,),
        "layernorm.weight": (d,),
        "layernorm.bias": (d,),
    }
    for i in range(depth):
        p = f"encoder.layer.{i}"
        for n in ("norm1", "norm2"):
            shapes[f"{p}.{n}.weight"] = (d,)
            shapes[f"{p}.{n}.bias"] = (d,)
        for n in ("attention.attention.query", "attention.attention.key",
                  "attention.attention.value", "attention.output.dense"):
            shapes[f"{p}.{n}.weight"] = (d, d)
            shapes[f"{p}.{n}.bias"] = (d,)
        shapes[f"{p}.mlp.fc1.weight"] = (4 * d, d)
        shapes[f"{p}.mlp.fc1.bias"] = (4 * d,)
        shapes[f"{p}.mlp.fc2.weight"] = (d, 4 * d)
        shapes[f"{p}.mlp.fc2.bias"] = (d,)
        shapes[f"{p}.layer_scale1.lambda1"] = (d,)
        shapes[f"{p}.layer_scale2.lambda1"] = (d,)
    return shapes


@pytest.fixture(scope="module")
def dinov2_file(tmp_path_factory):
    from safetensors.numpy import save_file

    rng = np.random.default_rng(0)
    tensors = {k: (rng.standard_normal(s) * 0.02).astype(np.float32)
               for k, s in _hf_shapes().items()}
    path = tmp_path_factory.mktemp("dinov2") / "model.safetensors"
    save_file(tensors, str(path))
    return path, tensors


@pytest.fixture(scope="module")
def vit_reference():
    x = jax.ShapeDtypeStruct((1, 28, 28, 3), jnp.float32)
    return jax.eval_shape(B.DinoV2().init, jax.random.PRNGKey(0), x)["params"]


def test_dinov2_safetensors_round_trip_and_forward(dinov2_file, vit_reference):
    path, tensors = dinov2_file
    params = B.load_dinov2_safetensors(str(path), vit_reference)
    p = params
    # Every loaded leaf is the file's tensor, transposed from PyTorch's layout.
    np.testing.assert_array_equal(p["embeddings"]["cls_token"], tensors["embeddings.cls_token"])
    np.testing.assert_array_equal(p["embeddings"]["position_embeddings"],
                                  tensors["embeddings.position_embeddings"])
    np.testing.assert_array_equal(
        p["embeddings"]["projection"]["kernel"],
        tensors["embeddings.patch_embeddings.projection.weight"].transpose(2, 3, 1, 0))
    for i in (0, 11):
        layer, hf = p[f"layer_{i}"], f"encoder.layer.{i}"
        np.testing.assert_array_equal(layer["attention"]["query"]["kernel"],
                                      tensors[f"{hf}.attention.attention.query.weight"].T)
        np.testing.assert_array_equal(layer["attention"]["out"]["bias"],
                                      tensors[f"{hf}.attention.output.dense.bias"])
        np.testing.assert_array_equal(layer["fc1"]["kernel"], tensors[f"{hf}.mlp.fc1.weight"].T)
        np.testing.assert_array_equal(layer["layer_scale2"]["lambda1"],
                                      tensors[f"{hf}.layer_scale2.lambda1"])
        np.testing.assert_array_equal(layer["norm1"]["scale"], tensors[f"{hf}.norm1.weight"])
    np.testing.assert_array_equal(p["layernorm"]["bias"], tensors["layernorm.bias"])
    # Every file tensor but the (unused) mask token went somewhere: counts match.
    n_file = sum(v.size for k, v in tensors.items() if k != "embeddings.mask_token")
    assert sum(v.size for v in jax.tree_util.tree_leaves(params)) == n_file

    x = jax.random.uniform(jax.random.PRNGKey(0), (1, 28, 28, 3))
    y = jax.jit(B.DinoV2().apply)({"params": params}, x)
    assert y.shape == (1, 2, 2, 384) and bool(jnp.isfinite(y).all())


def test_dinov2_loader_names_missing_and_misshapen_keys(tmp_path, dinov2_file, vit_reference):
    from safetensors.numpy import save_file

    _, tensors = dinov2_file
    broken = dict(tensors)
    del broken["encoder.layer.3.mlp.fc2.bias"]
    save_file(broken, str(tmp_path / "missing.safetensors"))
    with pytest.raises(ValueError, match=r"missing key 'encoder\.layer\.3\.mlp\.fc2\.bias'"):
        B.load_dinov2_safetensors(str(tmp_path / "missing.safetensors"), vit_reference)
    broken = dict(tensors)
    broken["layernorm.weight"] = np.zeros(100, np.float32)
    save_file(broken, str(tmp_path / "shape.safetensors"))
    with pytest.raises(ValueError, match="layernorm.weight"):
        B.load_dinov2_safetensors(str(tmp_path / "shape.safetensors"), vit_reference)
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="junk.safetensors"):
        B.load_dinov2_safetensors(str(tmp_path / "junk.safetensors"), vit_reference)


def test_bicubic_matrix_matches_cubic_convolution_properties():
    # Same size: identity. Any size: rows are partitions of unity.
    np.testing.assert_allclose(B.bicubic_matrix(37, 37), np.eye(37), atol=1e-6)
    for n_in, n_out in [(37, 16), (37, 2), (4, 9)]:
        np.testing.assert_allclose(B.bicubic_matrix(n_in, n_out).sum(1), 1.0, atol=1e-6)
    # The kernel is symmetric: the weights at 1 - t are those at t, reversed.
    for t in (0.1, 0.25, 0.4):
        np.testing.assert_allclose(B._cubic_weights(1 - t), B._cubic_weights(t)[::-1], atol=1e-12)
    # Hand-computed PyTorch weights (A = -0.75) at t = 0.25.
    np.testing.assert_allclose(B._cubic_weights(0.25),
                               [-0.10546875, 0.87890625, 0.26171875, -0.03515625])


def test_position_interpolation_keeps_cls_and_resamples_grid():
    g, d = 4, 8
    pos = jax.random.normal(jax.random.PRNGKey(0), (1, 1 + g * g, d))
    same = B.interpolate_positions(pos, g, g)
    np.testing.assert_array_equal(same, pos)
    out = B.interpolate_positions(pos, 2, 3)
    assert out.shape == (1, 1 + 6, d)
    np.testing.assert_array_equal(out[:, 0], pos[:, 0])
    grid = np.asarray(pos[0, 1:]).reshape(g, g, d)
    expect = np.einsum("ij,jkd->ikd", B.bicubic_matrix(g, 2), grid)
    expect = np.einsum("kj,ijd->ikd", B.bicubic_matrix(g, 3), expect)
    np.testing.assert_allclose(out[0, 1:], expect.reshape(6, d), atol=1e-5)


# ------------------------------------------- DINOv2 against an independent implementation
@pytest.fixture(scope="module")
def dinov2_scaled_file(tmp_path_factory):
    """Random weights at trained-like scales (norm gains ~1, linear weights ~1/sqrt(fan-in),
    layer scales 0.2-1), so that every block changes the tokens and a wrong piece shows."""
    from safetensors.numpy import save_file

    rng = np.random.default_rng(1)
    tensors = {}
    for k, shape in _hf_shapes().items():
        if k.endswith(("norm1.weight", "norm2.weight", "layernorm.weight")):
            t = 1.0 + 0.1 * rng.standard_normal(shape)
        elif "lambda1" in k:
            t = rng.uniform(0.2, 1.0, shape)
        elif k.endswith("weight"):
            t = rng.standard_normal(shape) / np.sqrt(np.prod(shape[1:]))
        elif k.endswith(("cls_token", "position_embeddings")):
            t = 0.5 * rng.standard_normal(shape)
        else:  # biases, mask token
            t = 0.1 * rng.standard_normal(shape)
        tensors[k] = t.astype(np.float32)
    path = tmp_path_factory.mktemp("dinov2_scaled") / "model.safetensors"
    save_file(tensors, str(path))
    return path


@pytest.mark.parametrize("hw", [28, 224])
def test_dinov2_matches_transformers_on_the_same_weights(tmp_path, dinov2_scaled_file,
                                                         vit_reference, hw):
    """Our ViT-S/14 and `transformers`' Dinov2Model (PyTorch, CPU), both loaded from the same
    random HF-layout safetensors file, give the same patch tokens after the final norm. 224²
    (16² patches) also checks the bicubic resampling of the 37² position grid."""
    import os

    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # everything is local; never ask a hub
    torch = pytest.importorskip("torch")  # the `crosscheck` extra
    transformers = pytest.importorskip("transformers")
    import shutil

    path = dinov2_scaled_file
    # facebook/dinov2-small's config, and the weights file as a local model directory: the
    # library reads the published key layout itself (transformers 5 renames keys on load).
    transformers.Dinov2Config(
        hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
        patch_size=14, image_size=518, layer_norm_eps=1e-6, hidden_act="gelu", qkv_bias=True,
        layerscale_value=1.0, use_swiglu_ffn=False, drop_path_rate=0.0).save_pretrained(tmp_path)
    shutil.copy(path, tmp_path / "model.safetensors")
    ref, info = transformers.Dinov2Model.from_pretrained(
        str(tmp_path), local_files_only=True, output_loading_info=True)
    ref = ref.float().eval()
    assert not info["missing_keys"] and not info["mismatched_keys"], info

    x = np.random.default_rng(hw).standard_normal((2, hw, hw, 3)).astype(np.float32)
    with torch.no_grad():
        want = ref(pixel_values=torch.from_numpy(x.transpose(0, 3, 1, 2))).last_hidden_state
    g = hw // 14
    want = want[:, 1:].numpy().reshape(2, g, g, 384)  # patch tokens, row-major like ours

    params = B.load_dinov2_safetensors(str(path), vit_reference)
    got = np.asarray(jax.jit(B.DinoV2().apply)({"params": params}, jnp.asarray(x)))
    assert got.shape == want.shape
    assert want.std() > 0.5  # O(1) tokens after the final norm: a comparison of substance
    # float32 through 12 blocks in two libraries (XLA vs PyTorch kernels): measured max error
    # 3.3e-6 (28²) and 4.3e-6 (224²) on tokens up to 4.5. The bound is ~12x that; the subtlest
    # wrong piece tried, the tanh-approximate GELU instead of the exact one, is off by 7e-4.
    err = np.abs(got - want)
    assert err.max() < 5e-5, (err.max(), np.abs(want).max())


# ------------------------------------ the paper preset's frozen vit_s14, trained end to end
def test_paper_preset_frozen_vit_stays_bit_identical_while_the_rest_trains(dinov2_file):
    """The paper preset (frozen DINOv2 ViT-S/14 from a weights file), shrunk where it does not
    matter (28² images, hidden 32, a 2-layer transformer, chunk 8), trained 3 steps with the
    real step function: every backbone parameter is bit-identical to the file's, every other
    parameter moved (weight decay off, so a move is the gradient's doing)."""
    from jaxact import config
    from jaxact.models import ACT
    from jaxact.train import make_train_step, step_key

    path, tensors = dinov2_file
    cfg = config.preset("paper", image_size=28, hidden=32, ff=64, heads=4, enc_layers=1,
                        dec_layers=2, cvae_layers=1, chunk=8, batch_size=2, weight_decay=0.0,
                        vit_weights=str(path))
    assert cfg.backbone == "vit_s14" and cfg.freeze_backbone
    act_cfg = config.TrainConfig.act_config(cfg, n_cameras=3)
    step_fn, optimizer = make_train_step(*step_key(cfg, act_cfg))
    # The state init_state builds (ACT params, the file's backbone, the optimizer's state),
    # with the ACT part drawn in numpy from traced shapes: compiling the ViT's initialiser
    # would double this test's time for values the file replaces anyway.
    zeros = {"images": jnp.zeros((1, 3, 28, 28, 3), jnp.uint8), "state": jnp.zeros((1, 10)),
             "ft": jnp.zeros((1, 6)), "actions": jnp.zeros((1, 8, 10)),
             "action_mask": jnp.ones((1, 8), bool)}
    shapes = jax.eval_shape(lambda: ACT(act_cfg).init(
        {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1),
         "latent": jax.random.PRNGKey(2)}, zeros, train=True))["params"]
    r = np.random.default_rng(0)
    params = {k: jax.tree_util.tree_map(
        lambda x: jnp.asarray(0.1 * r.standard_normal(x.shape), jnp.float32), v)
        for k, v in shapes.items() if k != "backbone"}
    params["backbone"] = B.load_dinov2_safetensors(str(path), shapes["backbone"])
    state = {"step": jnp.zeros((), jnp.int32), "params": params,
             "opt_state": optimizer(params).init(params)}
    before = jax.tree_util.tree_map(np.array, state["params"])
    np.testing.assert_array_equal(before["backbone"]["layer_0"]["fc1"]["kernel"],
                                  tensors["encoder.layer.0.mlp.fc1.weight"].T)
    for i in range(3):
        batch = {"images": jnp.asarray(r.integers(0, 256, (2, 3, 28, 28, 3)), jnp.uint8),
                 "state": jnp.asarray(r.standard_normal((2, 10)), jnp.float32),
                 "ft": jnp.asarray(r.standard_normal((2, 6)), jnp.float32),
                 "actions": jnp.asarray(r.standard_normal((2, 8, 10)), jnp.float32),
                 "action_mask": jnp.ones((2, 8), bool)}
        state, metrics = step_fn(state, batch, jax.random.PRNGKey(0), 1e-3)
        assert bool(metrics["finite"])
    after = jax.tree_util.tree_map(np.array, state["params"])
    flat_b = jax.tree_util.tree_flatten_with_path(before)[0]
    flat_a = dict(jax.tree_util.tree_flatten_with_path(after)[0])
    frozen = moved = 0
    for key, old in flat_b:
        name = "/".join(str(getattr(k, "key", k)) for k in key)
        if name.startswith("backbone/"):
            np.testing.assert_array_equal(flat_a[key], old, err_msg=name)
            frozen += 1
        elif name.endswith("/key/bias"):
            # A key bias adds q.b to every logit of a query: softmax ignores it, so its
            # gradient is zero in exact arithmetic (only rounding can move it; weight decay is
            # off here). Not evidence either way.
            continue
        else:
            assert not np.array_equal(flat_a[key], old), f"{name} did not train"
            moved += 1
    assert frozen == len(tensors) - 1 and moved > 20  # every file tensor but the mask token
