import pytest
import torch

from hpo_nowcast.config import ModelConfig
from hpo_nowcast.models.model import Seq2Seq

CELLS = ("rnn", "gru", "lstm")


def make(cell="gru", layers=1, dropout=0.2, recurrent=False, hidden=12, observation=False):
    torch.manual_seed(0)
    config = ModelConfig(
        cell=cell,
        num_layers=layers,
        hidden_units=hidden,
        dropout=dropout,
        recurrent_dropout=recurrent,
        observation_dropout=observation,
    )
    return Seq2Seq(input_size=10, output_size=4, encoder_steps=25, decoder_steps=30, config=config)


@pytest.mark.parametrize("cell", CELLS)
@pytest.mark.parametrize("layers", [1, 2])
def test_shapes(cell, layers):
    model = make(cell, layers)
    x = torch.randn(7, 25, 10)
    assert model(x).shape == (7, 30, 4)
    model.eval()
    assert model.sample(x, samples=5).shape == (5, 7, 30, 4)
    assert len(model.encoder) == len(model.decoder) == layers


def test_lstm_hands_h_and_c_to_the_decoder():
    model = make("lstm", 2).eval()
    seen = []
    model.decoder[1].register_forward_hook(lambda m, inputs, out: seen.append(inputs[1]))
    model(torch.randn(3, 25, 10))
    h, c = seen[0]
    assert h.shape == c.shape == (1, 3, 12)
    assert not torch.equal(h, c)


def test_decoder_is_fed_z_T_at_every_step():
    # With torch's kernels the decoder layer is an nn.GRU call, so a hook sees its input (by
    # default it runs step by step with z_T's projection computed once:
    # test_the_constant_input_decoder_matches_torchs_kernels).
    model = make("gru", 1, dropout=0.0).train()
    model.constant_input_training = False
    fed = []
    model.decoder[0].register_forward_hook(lambda m, inputs, out: fed.append(inputs[0]))
    x = torch.randn(2, 25, 10)
    encoded, _ = model.encoder[0](x)
    model(x)
    torch.testing.assert_close(fed[0], encoded[:, -1:, :].expand(-1, 30, -1))


@pytest.mark.parametrize("cell", CELLS)
@pytest.mark.parametrize("recurrent", [False, True])
def test_mc_switch(cell, recurrent):
    model = make(cell, 1, dropout=0.3, recurrent=recurrent).eval()
    x = torch.randn(4, 25, 10)
    off = model.sample(x, samples=6)
    assert torch.equal(off[0], off[5])  # switch off: deterministic, even with one layer
    torch.testing.assert_close(off[0], model(x))
    model.mc_dropout = True
    on = model.sample(x, samples=6)
    assert not torch.allclose(on[0], on[1])
    assert model.training is False


def test_no_dropout_means_no_spread_even_with_mc_on():
    model = make(dropout=0.0).eval()
    model.mc_dropout = True
    out = model.sample(torch.randn(2, 25, 10), samples=4)
    assert torch.equal(out[0], out[3])


@pytest.mark.parametrize("recurrent", [False, True])
def test_explicit_masks_reproduce_a_realization(recurrent):
    model = make("lstm", 2, dropout=0.5, recurrent=recurrent, observation=True).eval()
    model.mc_dropout = True
    x = torch.randn(3, 25, 10)
    masks = model.draw_masks(3, torch.Generator().manual_seed(4))
    assert set(masks) >= {"encoder_input.0", "encoder_input.1", "decoder_input.0", "output"}
    assert recurrent == ("encoder_state.0" in masks)
    torch.testing.assert_close(model(x, masks), model(x, masks))
    ones = {k: torch.ones_like(v) for k, v in masks.items()}
    model.mc_dropout = False
    torch.testing.assert_close(model(x, ones), model(x))


def test_observations_are_not_masked_by_default():
    model = make(dropout=0.5).train()
    model.constant_input_training = False  # torch's decoder layer, so the hook sees its input
    assert "encoder_input.0" not in model.draw_masks(1)
    seen, fed = [], []
    model.encoder[0].register_forward_hook(lambda m, inputs, out: seen.append(inputs[0]))
    model.decoder[0].register_forward_hook(lambda m, inputs, out: fed.append(inputs[0]))
    x = torch.randn(2, 25, 10)
    model(x)
    assert torch.equal(seen[0], x)
    decoder_input = fed[0]  # z_T masked once for the whole horizon: time-locked
    assert torch.equal(decoder_input, decoder_input[:, :1].expand(-1, 30, -1))
    assert (decoder_input == 0).any()


def test_masks_are_time_locked():
    """The same input mask applies at every encoder step (a dropped variable stays dropped)."""
    model = make(dropout=0.5, observation=True).eval()
    masks = model.draw_masks(1, torch.Generator().manual_seed(0))
    seen = []
    model.encoder[0].register_forward_hook(lambda m, inputs, out: seen.append(inputs[0]))
    model(torch.ones(1, 25, 10), masks)
    steps = seen[0][0]  # (25, 10)
    assert torch.equal(steps, steps[:1].expand(25, -1))
    assert set(steps[0].tolist()) <= {0.0, 2.0}


@pytest.mark.parametrize(
    "cell, layers, recurrent",
    [("gru", 1, False), ("lstm", 1, False), ("rnn", 2, False), ("gru", 1, True)],
)
def test_sample_equals_the_full_forward_of_every_realization(cell, layers, recurrent):
    # With no mask on the encoder, sample() runs it once per window; the result must be
    # what the network gives each realization run on its own.
    model = make(cell, layers, dropout=0.3, recurrent=recurrent).eval()
    model.mc_dropout = True
    x = torch.randn(3, 25, 10)
    fast = model.sample(x, samples=5, generator=torch.Generator().manual_seed(1))
    masks = model.draw_masks(15, torch.Generator().manual_seed(1))
    full = model(x.repeat(5, 1, 1), masks).view(5, 3, 30, 4)
    torch.testing.assert_close(fast, full)


@pytest.mark.parametrize("cell", CELLS)
@pytest.mark.parametrize("hybrid", [False, True])
def test_the_constant_input_decoder_matches_torchs_kernels(cell, hybrid):
    # The first decoder layer runs step by step with z_T's projection computed once, in
    # training and inference; torch's kernels (constant_input_training False, training mode)
    # must give the same output and the same gradients.
    torch.manual_seed(1)
    config = ModelConfig(
        cell=cell, num_layers=2, hidden_units=16, dropout=0.3, skip="linear" if hybrid else "none"
    )
    model = Seq2Seq(input_size=10, output_size=4, encoder_steps=25, decoder_steps=30, config=config)
    if hybrid:
        torch.nn.init.normal_(model.head.weight)  # the hybrid's head starts at zero
    x = torch.randn(6, 25, 10)
    masks = model.draw_masks(6, torch.Generator().manual_seed(2))
    with torch.no_grad():
        stepped = model.eval()(x, masks)
    gradients = {}
    for constant_input in (False, True):
        model.constant_input_training = constant_input
        model.zero_grad()
        out = model.train()(x, masks)
        torch.testing.assert_close(out, stepped, rtol=1e-5, atol=1e-5)
        out.square().mean().backward()
        gradients[constant_input] = [
            p.grad.clone() for p in model.parameters() if p.grad is not None
        ]
    for torchs, ours in zip(gradients[False], gradients[True], strict=True):
        torch.testing.assert_close(ours, torchs, rtol=1e-4, atol=1e-6)


def test_masks_are_drawn_on_the_inputs_device():
    """A GPU forward pass with dropout needs its masks on the GPU: they follow the input."""
    model = Seq2Seq(3, 2, 8, 5, ModelConfig(cell="gru", hidden_units=8, dropout=0.3, num_layers=2))
    meta = torch.device("meta")  # a device other than the CPU, on any machine
    masks = model.draw_masks(4, device=meta)
    assert masks and all(m.device == meta for m in masks.values())
    seeded = model.draw_masks(4, torch.Generator().manual_seed(1), device=meta)
    assert all(m.device == meta for m in seeded.values())  # drawn on the CPU, then moved
    seen = []
    original = model.draw_masks
    model.draw_masks = lambda *a, **k: seen.append(k.get("device")) or original(*a, **k)
    model.train()
    model(torch.zeros(2, 8, 3))
    model.sample(torch.zeros(2, 8, 3), samples=3)
    assert seen == [torch.device("cpu"), torch.device("cpu")]  # the input's device, both paths
