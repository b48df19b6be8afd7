"""One optimiser for the whole cascade: Adam over the stacked parameters, each level its own step size and clip.

The paper gives every policy of the cascade its own Adam, with step size ``lr * omega^(1-k)`` for
pi_k, and every policy's gradient clipped to ``max_grad_norm`` on its own. Adam is elementwise,
so one Adam over the stacked ``(N, ...)`` tensors computes every level's moments exactly as N
Adams would; what differs per level is kept exact around it:

- the clip: each level's gradient norm is computed from the stacked gradients in one pass and
  each level's gradients scaled by its own factor, as
  ``torch.nn.utils.clip_grad_norm_`` would for that level alone (the value head, on the visible
  policy's trunk, counts towards level 0's norm; a separate value trunk is clipped on its own);
- the step size: Adam steps every level at the visible policy's step size, then the steps of the
  deeper levels are scaled by ``omega^(1-k)`` (Adam's step is proportional to its step size).

The stacked parameters of all levels live in one ``(N, P)`` buffer, level k's in row k
(``LevelBuffer``: each parameter's data is a view into it), and the gradients of a loss are
written into a second one by a single concatenation, so that a minibatch step is a handful of
operations on two tensors whatever the number of parameters: the per-level norms one reduction
over rows, the clip one product, Adam one fused step over the buffer and the value head's, the step
sizes one product over rows 1..N-1. Level 0 and the value head take torch's Adam step (bit for
bit for one-policy baselines); the deeper levels the same step within float32 rounding.
"""

from __future__ import annotations

import numpy as np
import torch

from agent.networks import Cascade

CLIP_EPS = 1e-6
"""Added to the norm before dividing, as ``torch.nn.utils.clip_grad_norm_`` does."""


class LevelBuffer:
    """Stacked parameters ``(L, ...)`` moved into one ``(L, P)`` buffer, with a buffer of the same shape for
    their gradients: each parameter's data becomes the view of its columns, so the module that owns it
    computes with it as before, and Adam updates the buffer."""

    def __init__(self, parameters: list[torch.nn.Parameter], levels: int):
        self.parameters = parameters
        self.levels = levels
        self.columns: dict[torch.nn.Parameter, slice] = {}
        widths = [p[0].numel() for p in parameters]
        first = parameters[0]
        self.data = torch.empty(levels, sum(widths), dtype=first.dtype, device=first.device, requires_grad=True)
        """The leaf Adam updates; the parameters are views of it."""
        self.grad = torch.zeros_like(self.data, requires_grad=False)
        self.data.grad = self.grad
        start = 0
        with torch.no_grad():
            for p, width in zip(parameters, widths):
                if p.shape[0] != levels:
                    raise ValueError(f"a stacked parameter of shape {tuple(p.shape)} does not have {levels} levels")
                columns = slice(start, start + width)
                view = self.data[:, columns].view(p.shape)
                view.copy_(p)
                p.data = view
                self.columns[p] = columns
                start += width

    def set_grads(self, grads) -> None:
        """Each parameter's gradient (its shape, in ``parameters`` order) into the buffer, in one copy."""
        torch.cat([g.reshape(self.levels, -1) for g in grads], dim=1, out=self.grad)

    def grad_of(self, parameter: torch.nn.Parameter) -> torch.Tensor:
        """The view of ``parameter``'s gradient in the buffer."""
        return self.grad[:, self.columns[parameter]].view(parameter.shape)


class CascadeAdam:
    """Adam over a cascade's stacked parameters: level k steps at ``lr * level_scales[k]``, clipped on its own.

    Built before the cascade is moved or copied: it moves the cascade's parameters into its buffers.
    ``step(loss)`` takes the gradients of ``loss`` itself (``torch.autograd.grad``, straight into the
    buffer: nothing accumulates in the parameters' ``.grad``), clips and steps.
    """

    def __init__(self, cascade: Cascade, lr: float, level_scales, *, eps: float, max_grad_norm: float, fused: bool):
        self.cascade = cascade
        self.levels = cascade.num_policies
        self.policy = LevelBuffer(cascade.policy_parameters(), self.levels)
        self.value = LevelBuffer(cascade.value_parameters(), 1)
        self.parameters = self.policy.parameters + self.value.parameters
        self.max_grad_norm = float(max_grad_norm)
        self.adam = torch.optim.Adam([self.policy.data, self.value.data], lr=lr, eps=eps, fused=fused)
        """Fused: one kernel for both buffers instead of a few small ops per parameter."""
        scales = torch.as_tensor(np.asarray(level_scales, dtype=np.float64)[1:], dtype=self.policy.data.dtype)
        self._deeper_scale = scales.to(self.policy.data.device).unsqueeze(1)
        """Level k's step size over the visible's, for k >= 1, one per row."""
        self._before = torch.empty_like(self.policy.grad[1:])
        """The deeper levels' parameters before a step (preallocated: written every minibatch)."""

    @property
    def lr(self) -> float:
        """The visible policy's step size."""
        return self.adam.param_groups[0]["lr"]

    @lr.setter
    def lr(self, value: float) -> None:
        self.adam.param_groups[0]["lr"] = float(value)

    def step_sizes(self) -> list[float]:
        """Each level's step size, the visible policy's first."""
        return [self.lr] + [self.lr * float(s) for s in self._deeper_scale.flatten()]

    def set_grads(self, grads) -> None:
        """The gradient of every parameter (``parameters`` order, each of its parameter's shape)."""
        count = len(self.policy.parameters)
        self.policy.set_grads(grads[:count])
        self.value.set_grads(grads[count:])

    def grad_of(self, parameter: torch.nn.Parameter) -> torch.Tensor:
        buffer = self.policy if parameter in self.policy.columns else self.value
        return buffer.grad_of(parameter)

    def backward(self, loss: torch.Tensor) -> None:
        """The gradients of ``loss`` into the buffers (a parameter it does not reach gets zeros)."""
        self.set_grads(torch.autograd.grad(loss, self.parameters, allow_unused=True, materialize_grads=True))

    @torch.no_grad()
    def clip_grads(self) -> None:
        """Scale each level's gradients to a norm of at most ``max_grad_norm``: the value head with level 0's
        (the shared trunk: one budget), or a separate value trunk's on its own."""
        norms = torch.linalg.vector_norm(self.policy.grad, dim=1)
        value_norm = torch.linalg.vector_norm(self.value.grad, dim=1)
        if self.cascade.value_trunk is None:
            value_norm = torch.hypot(norms[:1], value_norm)
            norms = torch.cat([value_norm, norms[1:]])
        for grad, level_norms in ((self.policy.grad, norms), (self.value.grad, value_norm)):
            grad.mul_(torch.clamp(self.max_grad_norm / (level_norms + CLIP_EPS), max=1.0).unsqueeze(1))

    @torch.no_grad()
    def apply(self) -> None:
        """Clip the gradients in the buffers, then one Adam step of every level at its own step size."""
        self.clip_grads()
        deeper = self.levels > 1
        if deeper:
            self._before.copy_(self.policy.data[1:])
        self.adam.step()
        if deeper:  # level k's step scaled from the visible's step size to its own
            self.policy.data[1:].sub_(self._before).mul_(self._deeper_scale).add_(self._before)

    def step(self, loss: torch.Tensor) -> None:
        """One minibatch step on ``loss``: its gradients, the clip, the Adam step."""
        self.backward(loss)
        self.apply()

    # --- saving, in the per-level format of the stored files -------------------------------------
    def _entries(self):
        """(level, its parameter number, buffer, level's row, columns, shape) of every stored array."""
        numbers: dict[int, int] = {}
        for name, parameter, k in self.cascade.level_arrays():
            number = numbers.get(k, 0)
            numbers[k] = number + 1
            buffer = self.policy if parameter in self.policy.columns else self.value
            yield name, k, number, buffer, buffer.columns[parameter], tuple(parameter.shape[1:])

    def state_arrays(self) -> dict[str, dict[str, dict[str, np.ndarray]]]:
        """Adam's state as ``{level: {parameter number: {step, exp_avg, exp_avg_sq}}}``: level k's parameters
        numbered in ``Cascade.level_arrays`` order (the format of the per-level Adams of earlier code)."""
        state: dict = {}
        for _, k, number, buffer, columns, shape in self._entries():
            entries = self.adam.state.get(buffer.data)
            if not entries:
                continue  # no step taken yet
            row = k if buffer is self.policy else 0
            state.setdefault(str(k), {})[str(number)] = {
                "step": entries["step"].detach().cpu().numpy().copy(),
                **{
                    key: entries[key][row, columns].reshape(shape).detach().cpu().numpy().copy()
                    for key in ("exp_avg", "exp_avg_sq")
                },
            }
        return state

    def load_state_arrays(self, state: dict) -> None:
        """Restore what ``state_arrays`` returned (or the per-level Adams of earlier code wrote)."""
        gathered: dict[int, dict] = {}
        for name, k, number, buffer, columns, shape in self._entries():
            entries = state.get(str(k), {}).get(str(number))
            if entries is None:
                continue
            index = 0 if buffer is self.policy else 1
            slot = gathered.setdefault(
                index,
                {"step": None, "exp_avg": torch.zeros_like(buffer.grad), "exp_avg_sq": torch.zeros_like(buffer.grad)},
            )
            step = torch.as_tensor(np.array(entries["step"]), dtype=torch.float32)
            if slot["step"] is not None and float(slot["step"]) != float(step):
                raise ValueError(
                    f"Adam state of {name} is at step {float(step):g}, other levels at {float(slot['step']):g}"
                )
            slot["step"] = step
            row = k if buffer is self.policy else 0
            for key in ("exp_avg", "exp_avg_sq"):
                value = torch.as_tensor(np.array(entries[key]), dtype=buffer.grad.dtype)
                if tuple(value.shape) != shape:
                    raise ValueError(
                        f"Adam state {key} of {name} has shape {tuple(value.shape)}, the parameter {shape}"
                    )
                slot[key][row, columns] = value.reshape(-1).to(buffer.grad.device)
        saved = self.adam.state_dict()
        saved["state"] = gathered
        self.adam.load_state_dict(saved)  # puts each entry on its parameter's device, as fused Adam needs
