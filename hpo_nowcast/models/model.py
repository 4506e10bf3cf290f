"""The one encoder-decoder network, with the recurrent cell (RNN, GRU, LSTM) as a parameter.

The encoder reads x_1 .. x_T; the decoder starts from the encoder's final states and is fed
the encoder's last output z_T at each of its T' - T steps; a linear head maps each decoder
output to the K targets (the paper's f_t = W_zf z_t). See the paper's section 2.

With ``skip: linear`` the network is a hybrid: its output is a linear map of the flattened
window (started from the closed-form ridge solution, frozen or trained jointly) plus the
recurrent output, whose head starts at zero, so the untrained hybrid is exactly the ridge map
and the network learns the residual. Its first decoder layer reads, next to z_T, the linear
forecast of its own step, so it can bend that forecast non-linearly. The linear part has no
dropout: it is the same in every Monte Carlo realization and adds no variance to the band.
A guard scales the residual per target variable by a gain in [0, 1] fitted on validation
windows after training (``residual_gain``): where the network adds nothing, it gives the
channel back to the map.

Dropout here is Monte Carlo dropout (Gal and Ghahramani), explicit and separate from torch's
``nn.GRU(dropout=...)``, which acts only between stacked layers and only in training mode:

- default: *time-locked* masks, one per window and per realization, the same at every time
  step, on the decoder's input z_T, on the input of every stacked layer above the first and
  on the decoder output before the head. They act with one layer too.
- ``observation_dropout=True`` also masks the observed variables fed to the encoder. With
  only D = 10 physical variables a time-locked mask there deletes a variable's whole history
  from a fifth of the windows (p = 0.2); on the embedded data it doubled the validation loss
  after 25 epochs (0.0117 against 0.0060), so it is off by default.
- ``recurrent_dropout=True`` also masks the state carried into every step (one mask per
  window and layer, time-locked). The layers then run step by step, which is slower.

Dropout is active while training and, for Monte Carlo sampling, whenever ``mc_dropout`` is
set, whatever ``model.training`` says. Masks are drawn per realization, or passed in
explicitly so that another implementation (an exported model) can be checked mask for mask.
"""

from __future__ import annotations

import torch
from torch import nn

from hpo_nowcast.config import ModelConfig
from hpo_nowcast.models.safety import Safety

CELL_TYPES: dict[str, type[nn.RNNBase]] = {"rnn": nn.RNN, "gru": nn.GRU, "lstm": nn.LSTM}

Masks = dict[str, torch.Tensor]
State = torch.Tensor | tuple[torch.Tensor, torch.Tensor]


class Seq2Seq(nn.Module):
    """Encoder-decoder recurrent network mapping (batch, T, D) windows to (batch, T', K)."""

    def __init__(
        self,
        input_size: int,
        output_size: int,
        encoder_steps: int,
        decoder_steps: int,
        config: ModelConfig,
    ) -> None:
        super().__init__()
        self.config = config
        self.input_size, self.output_size = input_size, output_size
        self.encoder_steps, self.decoder_steps = encoder_steps, decoder_steps
        cell, hidden = CELL_TYPES[config.cell], config.hidden_units
        hybrid = config.skip == "linear"
        self.encoder = nn.ModuleList(
            cell(input_size if i == 0 else hidden, hidden, batch_first=True)
            for i in range(config.num_layers)
        )
        # The hybrid's decoder also reads the linear forecast of its step (K more inputs).
        self.decoder = nn.ModuleList(
            cell(hidden + (output_size if hybrid and i == 0 else 0), hidden, batch_first=True)
            for i in range(config.num_layers)
        )
        self.head = nn.Linear(hidden, output_size)
        self.skip: nn.Linear | None = None
        if hybrid:
            # float64: the tuned map's weights reach 1e4 on near-collinear windows, and their
            # cancellation in float32 would miss the map it was fitted as by up to 0.04.
            self.skip = nn.Linear(
                encoder_steps * input_size, decoder_steps * output_size, dtype=torch.float64
            )
            # Frozen from the start: a model built to continue a paused training, or loaded
            # from a checkpoint, must not train the map it holds.
            self.skip.requires_grad_(config.skip_training == "joint")
            # The recurrent part starts at zero, so the hybrid starts as the linear map.
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)
            # The guard: a gain per target variable on the recurrent residual, fitted on
            # validation windows once training ends (training.fit_residual_gain), so the
            # hybrid is never worse there than its own linear part. 1 until fitted.
            self.register_buffer("residual_gain", torch.ones(output_size))
        # The robust map, novelty switch and persistence hand-off (models/safety.py), fitted
        # after training; None until then, and for models saved before it existed.
        self.safety: Safety | None = None
        # Per target, the scaled value no output goes below (-inf: unbounded), set from
        # data.lower_bounds; None for a model without bounds.
        self.register_buffer("lower_bound", None)
        self.mc_dropout = False  # the switch that keeps dropout on at inference
        # Training too runs the first decoder layer with z_T's input projection computed once
        # (a third fewer FLOPs for one layer; benchmarks/train_throughput.py measures it
        # against torch's kernels, which recompute it at every step: set this False).
        self.constant_input_training = True

    def set_linear_map(self, weights: torch.Tensor, bias: torch.Tensor) -> None:
        """Start the hybrid's linear part from a fitted map (T*D -> T'*K); it stays frozen
        or trains as the config says (set when the model is built)."""
        if self.skip is None:
            raise ValueError("this model has no linear skip (model.skip: none)")
        with torch.no_grad():
            self.skip.weight.copy_(weights)
            self.skip.bias.copy_(bias)

    def set_safety(self, spec: dict | None) -> None:
        """Apply the safety described by ``spec`` (:func:`models.safety.fit_safety`'s)."""
        self.safety = None if spec is None else Safety(spec, self.input_size, self.output_size)

    def set_lower_bound(self, bound) -> None:
        """Hold every output at or above ``bound`` (K scaled values, -inf: none), or none."""
        self.lower_bound = None if bound is None else torch.as_tensor(bound, dtype=torch.float32)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # A hybrid saved before the guard existed has none: its gain stays 1 (no guard).
        key = prefix + "residual_gain"
        if self.skip is not None and key not in state_dict:
            state_dict[key] = torch.ones_like(self.residual_gain)
        if self.lower_bound is None and prefix + "lower_bound" in state_dict:  # a bounded model
            self.lower_bound = torch.empty_like(state_dict[prefix + "lower_bound"])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def dropout_active(self) -> bool:
        return self.config.dropout > 0 and (self.training or self.mc_dropout)

    def mask_shapes(self, batch: int) -> dict[str, tuple[int, int]]:
        """Name and shape of every dropout mask for ``batch`` windows (realizations)."""
        hidden = self.config.hidden_units
        shapes = {}
        for i in range(self.config.num_layers):
            if i > 0 or self.config.observation_dropout:
                shapes[f"encoder_input.{i}"] = (batch, self.input_size if i == 0 else hidden)
            shapes[f"decoder_input.{i}"] = (batch, hidden)
            if self.config.recurrent_dropout:
                shapes[f"encoder_state.{i}"] = (batch, hidden)
                shapes[f"decoder_state.{i}"] = (batch, hidden)
        shapes["output"] = (batch, hidden)
        return shapes

    def draw_masks(
        self,
        batch: int,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ) -> Masks:
        """Fresh inverted-dropout masks (0 or 1 / (1 - p)) for ``batch`` windows, on
        ``device`` (the input's; default the CPU). They are drawn on the generator's device,
        so a seeded CPU generator gives the same masks whatever the model runs on."""
        keep = 1 - self.config.dropout
        where = generator.device if generator is not None else device
        return {
            name: (
                torch.bernoulli(torch.full(shape, keep, device=where), generator=generator) / keep
            ).to(device or where or "cpu")
            for name, shape in self.mask_shapes(batch).items()
        }

    def forward(self, x: torch.Tensor, masks: Masks | None = None) -> torch.Tensor:
        """Predict (batch, T', K) from (batch, T, D); masks drawn here if dropout is active."""
        if masks is None and self.dropout_active:
            masks = self.draw_masks(x.shape[0], device=x.device)
        states, z_last = self._encode(x, masks)
        return self._safe(x, self._decode(states, z_last, self._linear(x), masks=masks))

    def sample(
        self,
        x: torch.Tensor,
        samples: int,
        generator: torch.Generator | None = None,
        masks: Masks | None = None,
    ) -> torch.Tensor:
        """``samples`` realizations (samples, batch, T', K) in one batched forward pass.

        Each realization of each window gets its own masks when dropout is active (or the
        given ``masks``, realization-major: row s * batch + b); with the switch off (and not
        training) all realizations are the same deterministic output. Where no mask acts on
        the encoder (the default with one layer), the encoder and the linear part are the
        same in every realization: they run once per window, and only the decoder runs per
        realization.
        """
        batch = x.shape[0]
        if masks is None and self.dropout_active:
            masks = self.draw_masks(samples * batch, generator, device=x.device)
        if masks is not None and any(name.startswith("encoder_") for name in masks):
            repeated = x.repeat(samples, 1, 1)  # realization-major
            states, z_last = self._encode(repeated, masks)
            out = self._decode(states, z_last, self._linear(repeated), masks=masks)
            out = self._safe(x, out)  # the safety sees the realizations of each window
        else:
            states, z_last = self._encode(x, None)
            linear = self._linear(x)
            out = self._decode(
                [_repeat_state(state, samples) for state in states],
                z_last.repeat(samples, 1, 1),
                None if linear is None else linear.repeat(samples, 1, 1),
                masks=masks,
            )
            out = self._safe(x, out)
        return out.view(samples, batch, self.decoder_steps, self.output_size)

    def _safe(self, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """The output as served: switched and handed over where the safety says so, and held
        at or above its lower bounds (not in training: a clipped output learns nothing)."""
        out = out if self.safety is None else self.safety(x, out)
        if self.lower_bound is None or self.training:
            return out
        return torch.maximum(out, self.lower_bound)

    def _linear(self, x: torch.Tensor) -> torch.Tensor | None:
        if self.skip is None:
            return None
        linear = self.skip(x.flatten(1).double()).to(x.dtype)
        return linear.view(-1, self.decoder_steps, self.output_size)

    def _encode(self, x: torch.Tensor, masks: Masks | None) -> tuple[list[State], torch.Tensor]:
        """The encoder's final state of every layer, and z_T (batch, 1, hidden)."""
        states, h = [], x
        for i, layer in enumerate(self.encoder):
            h, state = self._run(
                layer,
                _masked(h, masks, f"encoder_input.{i}"),
                None,
                masks=masks,
                state_mask_name=f"encoder_state.{i}",
            )
            states.append(state)
        return states, h[:, -1:, :]

    def _decode(
        self,
        states: list[State],
        z_last: torch.Tensor,
        linear: torch.Tensor | None,
        masks: Masks | None,
    ) -> torch.Tensor:
        d = z_last  # (batch, 1, hidden): z_T, fed at every decoder step
        for i, layer in enumerate(self.decoder):
            d = _masked(d, masks, f"decoder_input.{i}")
            constant_input = self.constant_input_training or not self.training
            if i == 0 and constant_input and not (masks and "decoder_state.0" in masks):
                # The input projection of z_T is computed once, not per step.
                d = _constant_input_layer(
                    layer, d[:, 0], linear, state=states[0], steps=self.decoder_steps
                )
                continue
            if i == 0:
                d = d.expand(-1, self.decoder_steps, -1)
                if linear is not None:
                    d = torch.cat([d, linear], dim=-1)  # (batch, T', hidden + K)
            d, _ = self._run(layer, d, states[i], masks=masks, state_mask_name=f"decoder_state.{i}")
        out = self.head(_masked(d, masks, "output"))  # (batch, T', K)
        return out if linear is None else linear + self._guarded(out)

    def _guarded(self, residual: torch.Tensor) -> torch.Tensor:
        """The hybrid's recurrent residual scaled by its guard, per target variable."""
        return self.residual_gain * residual

    def _run(
        self,
        layer: nn.RNNBase,
        inputs: torch.Tensor,
        state: State | None,
        masks: Masks | None,
        state_mask_name: str,
    ) -> tuple[torch.Tensor, State]:
        state_mask = None if masks is None else masks.get(state_mask_name)
        if state_mask is None:
            return layer(inputs, state)
        # Step by step, masking the state carried into each step (h only, for the LSTM).
        outputs = []
        for t in range(inputs.shape[1]):
            if state is not None:
                state = _mask_state(state, state_mask)
            out, state = layer(inputs[:, t : t + 1], state)
            outputs.append(out)
        return torch.cat(outputs, dim=1), state


def _masked(h: torch.Tensor, masks: Masks | None, name: str) -> torch.Tensor:
    if masks is None or name not in masks:
        return h
    return h * masks[name][:, None, :]


def _constant_input_layer(
    layer: nn.RNNBase,
    z: torch.Tensor,
    linear: torch.Tensor | None,
    state: State,
    steps: int,
) -> torch.Tensor:
    """The first decoder layer, whose input z_T is the same at every step: (batch, steps, H).

    Its input projection W_ih z_T + b_ih is computed once (the hybrid adds its K per-step
    linear-forecast inputs), so each step costs only the recurrent product W_hh h. The gate
    equations are torch's own for ``nn.RNN``, ``nn.GRU`` (gates r, z, n) and ``nn.LSTM``
    (i, f, g, o); tests check the layer against torch's kernels.
    """
    hidden = layer.hidden_size
    w_ih, w_hh, b_ih, b_hh = (
        layer.weight_ih_l0,
        layer.weight_hh_l0,
        layer.bias_ih_l0,
        layer.bias_hh_l0,
    )
    projected = torch.addmm(b_ih, z, w_ih[:, :hidden].t())  # (batch, gates * H)
    per_step = None if linear is None else linear @ w_ih[:, hidden:].t()  # (batch, T', gates*H)
    lstm = isinstance(layer, nn.LSTM)
    h, c = (state[0][0], state[1][0]) if lstm else (state[0], None)
    outputs = []
    for t in range(steps):
        gi = projected if per_step is None else projected + per_step[:, t]
        gh = torch.addmm(b_hh, h, w_hh.t())
        if lstm:
            i, f, g, o = (gi + gh).chunk(4, dim=1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
        elif isinstance(layer, nn.GRU):
            ir, iz, in_ = gi.chunk(3, dim=1)
            hr, hz, hn = gh.chunk(3, dim=1)
            r, update = torch.sigmoid(ir + hr), torch.sigmoid(iz + hz)
            n = torch.tanh(in_ + r * hn)
            h = n + update * (h - n)
        else:
            h = torch.tanh(gi + gh) if layer.nonlinearity == "tanh" else torch.relu(gi + gh)
        outputs.append(h)
    return torch.stack(outputs, dim=1)


def _repeat_state(state: State, samples: int) -> State:
    """A (layers, batch, hidden) state repeated realization-major along the batch."""
    if isinstance(state, tuple):
        return tuple(part.repeat(1, samples, 1) for part in state)
    return state.repeat(1, samples, 1)


def _mask_state(state: State, mask: torch.Tensor) -> State:
    if isinstance(state, tuple):  # LSTM (h, c): mask the hidden state, keep the cell memory
        return state[0] * mask[None], state[1]
    return state * mask[None]


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
