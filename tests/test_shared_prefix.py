"""The shared-prefix training forward (``CausalLM.hidden_states(share_prefix=True)``): a prefix that
every row begins with is computed once; the hidden states and every gradient equal the rows' full
forward (a float64 model, whose norms still normalise in float32 as HF's do, then float32), with
right padding, gradient checkpointing and rows that share a long prefix, one token or nothing; the
pad tokens are not computed at all."""
import pytest
import torch

from distill.qwen3.model import CausalLM, Qwen3Config


def _model(dtype=torch.float64, seed=0):
    cfg = Qwen3Config(vocab_size=97, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
                      num_key_value_heads=2, head_dim=8, max_position_embeddings=256, tie_word_embeddings=True)
    return CausalLM(cfg, seed=seed).to(dtype)


def _batch(prefix_len: int, lengths: list[int], seed: int = 0):
    """Rows = one shared prefix of ``prefix_len`` tokens + a random suffix of lengths[b], right-padded."""
    g = torch.Generator().manual_seed(seed)
    prefix = torch.randint(1, 97, (prefix_len,), generator=g)
    T = prefix_len + max(lengths)
    ids, attn = torch.zeros(len(lengths), T, dtype=torch.long), torch.zeros(len(lengths), T, dtype=torch.long)
    for b, n in enumerate(lengths):
        ids[b, :prefix_len] = prefix
        ids[b, prefix_len:prefix_len + n] = torch.randint(1, 97, (n,), generator=g)
        attn[b, :prefix_len + n] = 1
    return ids, attn


def _close(a, b, rel: float, name: str = ""):
    """Every element within ``rel`` of the largest magnitude of b (gradients are sums of many terms)."""
    err, scale = (a - b).abs().max().item(), b.abs().max().item()
    assert err <= rel * max(scale, 1e-30), f"{name}: max error {err:.3g} against a scale of {scale:.3g}"


def _grads(model, ids, attn, share: bool):
    model.zero_grad(set_to_none=True)
    h = model.hidden_states(ids, attn, share_prefix=share)
    w = torch.randn(h.shape, generator=torch.Generator().manual_seed(1), dtype=h.dtype)
    (h * w * attn[..., None]).sum().backward()  # a loss over the valid positions only
    return h.detach(), {n: p.grad.clone() for n, p in model.named_parameters()}


@pytest.mark.parametrize("prefix_len,lengths", [(12, [5, 9, 3]), (1, [4, 4]), (20, [1, 6]), (0, [7, 5, 2]),
                                                (9, [0, 6, 2]), (5, [3, 0, 0, 8])])
def test_equal_to_the_full_forward_float64(prefix_len, lengths):
    model = _model()
    ids, attn = _batch(prefix_len, lengths)
    h_full, g_full = _grads(model, ids, attn, share=False)
    h_shared, g_shared = _grads(model, ids, attn, share=True)
    valid = attn.bool()
    torch.testing.assert_close(h_shared[valid], h_full[valid], rtol=1e-10, atol=1e-10)
    for name in g_full:
        _close(g_shared[name], g_full[name], 1e-6, name)


def test_float32_and_gradient_checkpointing():
    model = _model(torch.float32)
    ids, attn = _batch(30, [10, 17, 4, 12])
    h_full, g_full = _grads(model, ids, attn, share=False)
    model.gradient_checkpointing = True
    model.train()
    h_shared, g_shared = _grads(model, ids, attn, share=True)
    valid = attn.bool()
    torch.testing.assert_close(h_shared[valid], h_full[valid], rtol=1e-5, atol=1e-5)
    for name in g_full:
        _close(g_shared[name], g_full[name], 1e-5, name)


def test_the_prefix_is_really_shared_and_pads_are_skipped():
    """The embedding and every MLP see the prefix once and each row's valid rest: P + sum of the rests'
    lengths tokens, not B * T; the pad positions of the output are 0."""
    model = _model()
    ids, attn = _batch(16, [3, 5, 4])
    seen, mlp = [], []
    model.embed_tokens.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].numel()))
    model.layers[1].mlp.register_forward_hook(lambda mod, inp, out: mlp.append(inp[0].shape[:-1].numel()))
    h = model.hidden_states(ids, attn, share_prefix=True)
    assert sum(seen) == sum(mlp) == 16 + 3 + 5 + 4
    assert h[~attn.bool()].abs().max() == 0
    seen.clear()
    model.hidden_states(ids, attn)
    assert sum(seen) == ids.numel()


def test_rows_that_are_only_the_prefix_take_the_plain_path():
    """Padded rows that add nothing to their common prefix leave no rest to pack: the rows in full."""
    model = _model()
    ids, attn = _batch(6, [0, 0])
    pads = torch.zeros(2, 3, dtype=torch.long)
    ids, attn = torch.cat([ids, pads], 1), torch.cat([attn, pads], 1)
    torch.testing.assert_close(model.hidden_states(ids, attn, share_prefix=True), model.hidden_states(ids, attn))


def test_left_padding_or_one_row_takes_the_plain_path():
    model = _model()
    ids, attn = _batch(8, [3, 5])
    left_ids, left_attn = ids.flip(1), attn.flip(1)
    torch.testing.assert_close(model.hidden_states(left_ids, left_attn, share_prefix=True),
                               model.hidden_states(left_ids, left_attn))
    torch.testing.assert_close(model.hidden_states(ids[:1], attn[:1], share_prefix=True),
                               model.hidden_states(ids[:1], attn[:1]))
