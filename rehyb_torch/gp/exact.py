"""Exact Gaussian-process regression with independent outputs batched over output dimensions.

Paper 1 eqs. (3)-(5) (``rehyb-d5.4-gp-system-identification.txt``, Sec. "Gaussian Process
Regression"), with an optional prior mean ``m(x)`` (e.g. a parametric model)::

    mu(x)      = m(x) + k(x)^T (K + sigma_on^2 I)^{-1} (y - m(X))                        (4)
    sigma^2(x) = k(x, x) - k(x)^T (K + sigma_on^2 I)^{-1} k(x)                           (5)

``sigma^2`` is the variance of the latent function ``f`` (add ``sigma_on^2`` for a noisy target).
All solves use one Cholesky factor per output, computed with bounded jitter escalation
(:func:`~rehyb_torch.gp.numerics.psd_cholesky`), cached and refreshed automatically whenever a
hyperparameter changes.
"""

from __future__ import annotations

import math
import warnings
import zlib
from typing import Any, Callable, Mapping

import torch
from torch import Tensor, nn

from ..threads import hot_path
from ._state import TransactionalLoad
from .constraints import Positive, register_constraint
from .kernels import SEARDKernel, StationaryKernel
from .numerics import (
    CholeskyError,
    NumericalWarning,
    check_finite,
    check_matrix,
    check_positive,
    default_max_condition,
    pivot_condition,
    psd_cholesky,
    solve_cholesky,
)
from .objective import lml_from_factor, lml_gradient_terms

__all__ = ["ExactGP", "MeanFunction"]

MeanFunction = Callable[[Tensor], Tensor]


class ExactGP(TransactionalLoad, nn.Module):
    """Exact GP regression, ``p`` independent outputs batched (one hyperparameter set per output).

    Args:
        input_dim: input dimension ``d``.
        output_dim: number of outputs ``p``.
        kernel: a kernel with ``batch_shape`` ``()`` (shared hyperparameters) or ``(p,)``;
            default ``SEARDKernel(input_dim, batch_shape=(p,))``.
        noise_std: observation noise standard deviation ``sigma_on`` (scalar or ``[p]``), > 0.
        mean: optional prior mean, an ``nn.Module`` or callable mapping ``[n, d] -> [n, p]``
            (``[n]`` accepted for ``p = 1``). Its parameters are fitted together with the kernel's.
        dtype, device: of parameters and stored data (default float64).
        jitter, max_jitter_tries: passed to :func:`psd_cholesky`.
        max_condition: largest accepted lower bound on the condition number of
            ``K + sigma_on^2 I`` (the pivot ratio of
            :func:`~rehyb_torch.gp.numerics.pivot_condition`; default
            :func:`~rehyb_torch.gp.numerics.default_max_condition`, ``1e12`` for float64). Above it
            a diagonal jitter sized to bring the ratio to ``max_condition`` is added and the
            matrix refactorised (at most 3 tries, then ``CholeskyError``); ``math.inf`` disables.

    ``load_state_dict`` is transactional (:class:`~rehyb_torch.gp._state.TransactionalLoad`):
    checkpoints with NaN/inf, inconsistent data shapes, a checksum that does not match their
    bytes (flipped bytes that stay finite) or a model that does not factorise are rejected and the
    model is left bit-identical.

    Every jitter (condition bound exceeded, or Cholesky failure) is reported: a
    :class:`~rehyb_torch.gp.numerics.NumericalWarning`, the per-output amount in
    :attr:`jitter_added` and the count of jittered factorisations in :attr:`jitter_events`.

    Buffers: ``train_X [N, d]``, ``train_Y [N, p]``, ``checksum [1]`` (CRC-32 of every other
    ``state_dict`` entry of the model, kernel and mean included, refreshed by ``state_dict()``;
    checkpoints without it, written before it existed, still load).
    Parameters: ``kernel.*``, ``raw_log_noise_std [p]`` (``sigma_on = exp(raw)``), ``mean.*``.
    """

    train_X: Tensor
    train_Y: Tensor
    _resizable_buffers = {"train_X": (0,), "train_Y": (0,)}  # [N, d], [N, p]: N follows the data
    _optional_state = ("checksum",)  # checkpoints written before the checksum existed still load

    def __init__(self, input_dim: int, output_dim: int = 1, kernel: StationaryKernel | None = None,
                 noise_std: float | Tensor = 0.1, mean: nn.Module | MeanFunction | None = None,
                 dtype: torch.dtype = torch.float64, device: torch.device | str | None = None,
                 jitter: float | None = None, max_jitter_tries: int = 6, max_condition: float | None = None) -> None:
        super().__init__()
        if not isinstance(input_dim, int) or input_dim < 1:
            raise ValueError(f"input_dim must be a positive int, got {input_dim!r}")
        if not isinstance(output_dim, int) or output_dim < 1:
            raise ValueError(f"output_dim must be a positive int, got {output_dim!r}")
        self.input_dim = input_dim
        self.output_dim = output_dim
        if kernel is None:
            kernel = SEARDKernel(input_dim, batch_shape=torch.Size([output_dim]), dtype=dtype, device=device)
        if getattr(kernel, "input_dim", input_dim) != input_dim:
            raise ValueError(f"kernel.input_dim={kernel.input_dim} does not match input_dim={input_dim}")
        kb = tuple(getattr(kernel, "batch_shape", ()))
        if kb not in ((), (output_dim,)):
            raise ValueError(f"kernel.batch_shape must be () or ({output_dim},), got {kb}")
        self.kernel = kernel
        self.raw_log_noise_std = nn.Parameter(torch.zeros(output_dim, dtype=dtype, device=device))
        register_constraint(self, "raw_log_noise_std", Positive())
        self.noise_std = noise_std
        if mean is not None and not callable(mean):
            raise ValueError(f"mean must be an nn.Module or a callable [n, d] -> [n, p], got {type(mean).__name__}")
        self.mean = mean  # registered as submodule when an nn.Module
        self.jitter = jitter
        self.max_jitter_tries = int(max_jitter_tries)
        mc = default_max_condition(dtype) if max_condition is None else float(max_condition)
        if not mc > 1.0:
            raise ValueError(f"max_condition must be > 1 (math.inf disables the check), got {max_condition!r}")
        self.max_condition = mc
        self.jitter_events = 0
        self.register_buffer("train_X", torch.zeros(0, input_dim, dtype=dtype, device=device))
        self.register_buffer("train_Y", torch.zeros(0, output_dim, dtype=dtype, device=device))
        self.register_buffer("checksum", torch.zeros(1, dtype=torch.int64, device=device))
        self._cache: dict[str, Tensor] | None = None
        self.register_load_state_dict_post_hook(ExactGP._after_load)

    # ------------------------------------------------------------------ properties
    @property
    def dtype(self) -> torch.dtype:
        return self.raw_log_noise_std.dtype

    @property
    def device(self) -> torch.device:
        return self.raw_log_noise_std.device

    @property
    def noise_std(self) -> Tensor:
        """Observation noise standard deviation ``sigma_on``, shape ``[p]``."""
        return self.raw_log_noise_std_constraint.transform(self.raw_log_noise_std)

    @noise_std.setter
    def noise_std(self, value: float | Tensor) -> None:
        t = check_positive(torch.as_tensor(value, dtype=torch.float64).detach().cpu(), "noise_std")
        try:
            t = t.broadcast_to(self.raw_log_noise_std.shape)
        except RuntimeError as e:
            raise ValueError(f"noise_std must be a scalar or of shape [{self.output_dim}], got {tuple(t.shape)}") from e
        with torch.no_grad():
            self.raw_log_noise_std.copy_(self.raw_log_noise_std_constraint.inverse_transform(t))

    @property
    def num_data(self) -> int:
        return int(self.train_X.shape[0])

    @property
    def jitter_added(self) -> Tensor:
        """Absolute diagonal jitter added by :func:`psd_cholesky` in the current factor, ``[p]``."""
        return self._ensure_cache()["jitter"]

    def hyperparameters(self) -> list[nn.Parameter]:
        """Parameters that define the posterior (kernel, noise and prior mean)."""
        return [p for p in self.parameters()]

    # ------------------------------------------------------------------ validation
    def _as_inputs(self, X: Tensor, name: str, min_rows: int = 1) -> Tensor:
        if isinstance(X, Tensor) and X.dim() == 1 and self.input_dim == 1 and name != "X":
            X = X.unsqueeze(-1)
        check_matrix(X, name, cols=self.input_dim, min_rows=min_rows)
        return X.to(dtype=self.dtype, device=self.device)

    def _as_targets(self, Y: Tensor, n: int) -> Tensor:
        if not isinstance(Y, Tensor):
            raise ValueError(f"Y must be a torch.Tensor of shape [{n}, {self.output_dim}], got {type(Y).__name__}")
        if Y.dim() == 1 and self.output_dim == 1:
            Y = Y.unsqueeze(-1)
        if Y.dim() != 2 or Y.shape != (n, self.output_dim):
            raise ValueError(f"Y must have shape [{n}, {self.output_dim}] (N matching X), got {tuple(Y.shape)}")
        if not Y.is_floating_point():
            raise ValueError(f"Y must be a floating point tensor, got dtype {Y.dtype}")
        check_finite(Y, "Y")
        return Y.to(dtype=self.dtype, device=self.device)

    def _prior_mean(self, X: Tensor) -> Tensor:
        """Prior mean ``m(X)``, ``[n, p]`` (zeros without a mean function)."""
        if self.mean is None:
            return torch.zeros(X.shape[0], self.output_dim, dtype=X.dtype, device=X.device)
        m = self.mean(X)
        if not isinstance(m, Tensor):
            m = torch.as_tensor(m, dtype=X.dtype, device=X.device)
        if m.dim() == 1 and self.output_dim == 1:
            m = m.unsqueeze(-1)
        if m.shape != (X.shape[0], self.output_dim):
            raise ValueError(f"mean function must return shape [{X.shape[0]}, {self.output_dim}], got {tuple(m.shape)}")
        check_finite(m, "mean function output")
        return m.to(X.dtype)

    # ------------------------------------------------------------------ factorisation
    def _param_key(self) -> Tensor:
        ps = [p.detach().reshape(-1).to(torch.float64) for p in self.parameters()]
        return torch.cat(ps) if ps else torch.zeros(0, dtype=torch.float64)

    def _gram(self, X: Tensor) -> Tensor:
        """Noise-free Gram matrix ``K [p, n, n]``."""
        K = self.kernel(X, X)
        return K.expand(self.output_dim, X.shape[0], X.shape[0]) if K.dim() == 2 else K

    def _factorise(self, X: Tensor, Y: Tensor) -> dict[str, Tensor]:
        """Cholesky factor ``L [p, N, N]``, ``alpha [p, N]``, residuals ``R [p, N]``, jitter ``[p]``.

        The regularised Gram matrix gets a diagonal jitter when its condition bound exceeds
        ``max_condition`` (:func:`pivot_condition`) or when the plain Cholesky fails
        (:func:`psd_cholesky`); either is reported (:class:`NumericalWarning`, ``jitter_events``).
        """
        R = (Y - self._prior_mean(X)).transpose(0, 1).contiguous()
        K = self._gram(X)
        n = X.shape[0]
        noise_var = (2.0 * self.raw_log_noise_std).exp()
        if torch.is_grad_enabled():
            Kt = K + noise_var[:, None, None] * torch.eye(n, dtype=K.dtype, device=K.device)
        else:  # same value, no extra n x n temporaries
            Kt = K.clone()
            Kt.diagonal(dim1=-2, dim2=-1).add_(noise_var[:, None])
        L, added = psd_cholesky(
            Kt, jitter=self.jitter, max_tries=self.max_jitter_tries, name="K + noise_std^2 I", check_finite=False
        )
        if math.isfinite(self.max_condition) and n > 1:
            diag = Kt.diagonal(dim1=-2, dim2=-1).detach() + added[:, None]
            if bool((added > 0).any()):
                Kt = self._add_diag(Kt, added)
            for k in range(4):
                ratio = pivot_condition(L.detach(), diag)
                bad = ratio > self.max_condition
                if not bool(bad.any()):
                    break
                if k == 3:
                    raise CholeskyError(
                        f"K + noise_std^2 I of size {n}x{n} stays ill-conditioned after 3 jitter tries: pivot "
                        f"condition bound {float(ratio.max()):.2e} > max_condition={self.max_condition:.0e}"
                    )
                # jitter that brings max(diag)/min(pivot) to max_condition (pivots grow by >= jitter)
                piv = diag.amax(-1) / ratio
                extra = torch.where(
                    bad, (diag.amax(-1) - self.max_condition * piv).clamp_min(0) / (self.max_condition - 1.0) * 10.0**k,
                    torch.zeros_like(piv),
                )
                added = added + extra
                diag = diag + extra[:, None]
                Kt = self._add_diag(Kt, extra)
                L, info = torch.linalg.cholesky_ex(Kt)
                if bool((info != 0).any()):
                    raise CholeskyError(f"K + noise_std^2 I of size {n}x{n} is not positive definite after jitter")
        if bool((added > 0).any()):
            self.jitter_events += 1
            warnings.warn(f"ExactGP: added diagonal jitter up to {float(added.max()):.1e} (noise variance "
                          f"{float(noise_var.min()):.1e}) to K + noise_std^2 I of size {n}x{n}: the matrix is "
                          f"ill-conditioned (condition bound > {self.max_condition:.0e}) or not positive definite",
                          NumericalWarning, stacklevel=3)
        alpha = solve_cholesky(L, R)
        if not torch.isfinite(alpha).all():
            raise ValueError("posterior weights alpha are not finite: the regularised Gram matrix is too ill-conditioned")
        return {"L": L, "alpha": alpha, "R": R, "jitter": added, "K": K}

    @staticmethod
    def _add_diag(A: Tensor, v: Tensor) -> Tensor:
        """``A + diag(v)`` batched (``v [p]``): a new tensor under autograd, in place otherwise."""
        if torch.is_grad_enabled():
            return A + v.to(A.dtype)[:, None, None] * torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
        A.diagonal(dim1=-2, dim2=-1).add_(v.to(A.dtype)[:, None])
        return A

    def _flops(self, n: int, m: int = 0, grad: bool = False) -> float:
        """Work estimate of one factorisation (+ gradient) or of predicting ``m`` points."""
        p, d = self.output_dim, self.input_dim
        if m:
            return float(p * m * n * (n + 4 * d))
        return float(p * (n**3 * (1.0 if grad else 1.0 / 3.0) + 4.0 * n * n * d))

    def _ensure_cache(self) -> dict[str, Tensor]:
        if self.num_data == 0:
            raise ValueError("the GP has no training data: call set_data(X [N, d], Y [N, p]) with N >= 1 first")
        key = self._param_key()
        c = self._cache
        if (
            c is None
            or c.get("mean_id") != id(self.mean)
            or c["L"].dtype != self.dtype
            or c["L"].device != self.device
            or c["key"].shape != key.shape
            or not torch.equal(c["key"], key)
        ):
            with torch.no_grad(), hot_path(self._flops(self.num_data), blas=False):
                c = self._factorise(self.train_X, self.train_Y)
            c.pop("K")
            c["key"] = key
            c["mean_id"] = id(self.mean)  # type: ignore[assignment]
            self._cache = c
        return c

    def refresh(self) -> None:
        """Recompute the cached factorisation (needed only if a mean callable changed hidden state)."""
        self._cache = None
        if self.num_data:
            self._ensure_cache()

    @staticmethod
    def _after_load(module: "ExactGP", incompatible: Any) -> None:
        module._cache = None

    @staticmethod
    def _crc_of(entries: Mapping[str, Tensor]) -> int:
        """CRC-32 over the names and bytes of ``entries`` (relative ``state_dict`` keys), in name order."""
        crc = 0
        for name in sorted(entries):
            t = entries[name]
            crc = zlib.crc32(f"{name}:{t.dtype}:{tuple(t.shape)}".encode(), crc)
            crc = zlib.crc32(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy(), crc)
        return crc & 0x7FFFFFFF

    def _save_to_state_dict(self, destination: Any, prefix: str, keep_vars: bool) -> None:
        # CRC-32 of every state_dict entry of this model (submodules included, as they are saved):
        # a checkpoint with flipped bytes is rejected at load even where the values stay finite
        entries: dict[str, Tensor] = {}
        for mname, mod in self.named_modules():
            for kind, tensors in (("p", mod._parameters), ("b", mod._buffers)):
                for n, t in tensors.items():
                    if t is None or n == "checksum" or (kind == "b" and n in mod._non_persistent_buffers_set):
                        continue
                    entries[f"{mname}.{n}" if mname else n] = t
        self.checksum.fill_(self._crc_of(entries))
        super()._save_to_state_dict(destination, prefix, keep_vars)

    def _load_from_state_dict(self, state_dict: Mapping[str, Any], prefix: str, local_metadata: dict, strict: bool,
                              missing_keys: list[str], unexpected_keys: list[str], error_msgs: list[str]) -> None:
        # The data buffers change size with the data set (``_resizable_buffers``: re-allocated by
        # TransactionalLoad). Everything is validated before any buffer is touched.
        for key, v in state_dict.items():
            if key.startswith(prefix) and isinstance(v, Tensor) and v.is_floating_point() and not bool(
                torch.isfinite(v).all()
            ):
                raise ValueError(f"state_dict[{key!r}] contains NaN or inf; a checkpoint must hold finite values")
        ck = prefix + "checksum"
        if ck in state_dict:
            stored = state_dict[ck]
            mine = {k[len(prefix):]: v for k, v in state_dict.items()
                    if k.startswith(prefix) and isinstance(v, Tensor) and k.rsplit(".", 1)[-1] != "checksum"}
            if not isinstance(stored, Tensor) or stored.numel() != 1 or int(stored.reshape(-1)[0]) != self._crc_of(mine):
                raise ValueError(f"corrupted ExactGP checkpoint: checksum mismatch ({ck!r} does not match the stored bytes)")
        new_shapes: dict[str, torch.Size] = {}
        for name, cols in (("train_X", self.input_dim), ("train_Y", self.output_dim)):
            key = prefix + name
            if key in state_dict:
                v = state_dict[key]
                if not isinstance(v, Tensor) or v.dim() != 2 or v.shape[1] != cols or not torch.isfinite(v).all():
                    raise ValueError(f"state_dict[{key!r}] must be a finite tensor of shape [N, {cols}]")
                new_shapes[name] = v.shape
        if len(new_shapes) == 2 and new_shapes["train_X"][0] != new_shapes["train_Y"][0]:
            raise ValueError(f"state_dict train_X and train_Y must have the same number of rows, got "
                             f"{tuple(new_shapes['train_X'])} and {tuple(new_shapes['train_Y'])}")
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        if ck in missing_keys:  # a checkpoint written before checksums existed
            missing_keys.remove(ck)

    def _validate_loaded(self) -> None:
        """After a load: refactorise (positive definite, finite ``alpha``) or raise ``ValueError``."""
        self._cache = None
        if self.num_data:
            try:
                self._ensure_cache()
            except ValueError as e:
                raise ValueError(f"the loaded GP does not factorise: {e}") from e

    # ------------------------------------------------------------------ public API
    def set_data(self, X: Tensor, Y: Tensor) -> "ExactGP":
        """Replace the training data and factorise ``K + sigma_on^2 I``.

        Args:
            X: ``[N, d]`` inputs, finite, ``N >= 1``.
            Y: ``[N, p]`` targets (``[N]`` for ``p = 1``), finite.

        Raises ``ValueError`` on bad input or a non positive-definite Gram matrix; the model
        (data and cached factor) is then left unchanged.
        """
        if not isinstance(X, Tensor):
            raise ValueError(f"X must be a torch.Tensor of shape [N, {self.input_dim}], got {type(X).__name__}")
        if X.dim() == 1 and self.input_dim == 1:
            X = X.unsqueeze(-1)
        check_matrix(X, "X", cols=self.input_dim, min_rows=1)
        X = X.to(dtype=self.dtype, device=self.device)
        Y = self._as_targets(Y, X.shape[0])
        with torch.no_grad(), hot_path(self._flops(X.shape[0]), blas=False):
            c = self._factorise(X, Y)  # raises before anything is stored
        c.pop("K")
        c["key"] = self._param_key()
        c["mean_id"] = id(self.mean)  # type: ignore[assignment]
        self.train_X = X.detach().clone()
        self.train_Y = Y.detach().clone()
        self._cache = c
        return self

    def add_data(self, Xn: Tensor, Yn: Tensor) -> "ExactGP":
        """Append ``B`` samples, extending the Cholesky factor by a block update in ``O(N^2 B)``.

        With ``L L^T = K + sigma^2 I`` for the current data, the new factor is
        ``[[L, 0], [V^T, L_22]]`` with ``V = L^{-1} k(X, Xn)`` and
        ``L_22 L_22^T = k(Xn, Xn) + sigma^2 I - V^T V`` (the rank-``B`` update used for streaming data,
        paper 1 Sec. II-B); ``alpha`` is then re-solved by two triangular solves. Falls back to a
        full :meth:`set_data` when the Schur complement needs more jitter than the existing factor.

        Args:
            Xn: ``[B, d]`` new inputs; Yn: ``[B, p]`` new targets (``[B]`` for ``p = 1``).

        Raises ``ValueError`` on bad input; the model is then unchanged.
        """
        if not isinstance(Xn, Tensor):
            raise ValueError(f"Xn must be a torch.Tensor of shape [B, {self.input_dim}], got {type(Xn).__name__}")
        if Xn.dim() == 1:
            Xn = Xn.unsqueeze(0) if self.input_dim > 1 or Xn.shape[0] == 1 else Xn.unsqueeze(-1)
        check_matrix(Xn, "Xn", cols=self.input_dim, min_rows=1)
        Xn = Xn.to(dtype=self.dtype, device=self.device)
        if isinstance(Yn, Tensor) and Yn.dim() == 1 and Xn.shape[0] == 1 and self.output_dim > 1:
            Yn = Yn.unsqueeze(0)
        if not isinstance(Yn, Tensor):
            raise ValueError(f"Yn must be a torch.Tensor of shape [{Xn.shape[0]}, {self.output_dim}], got {type(Yn).__name__}")
        try:
            Yn = self._as_targets(Yn, Xn.shape[0])
        except ValueError as e:
            raise ValueError(str(e).replace("Y must", "Yn must").replace("Y contains", "Yn contains")) from None
        if self.num_data == 0:
            return self.set_data(Xn, Yn)
        with torch.no_grad(), hot_path(self._flops(self.num_data, Xn.shape[0]), blas=False):
            c = self._ensure_cache()
            L, jit = c["L"], c["jitter"]  # [p, N, N], [p]
            n, b = L.shape[-1], Xn.shape[0]
            Rn = (Yn - self._prior_mean(Xn)).transpose(0, 1)  # [p, B]
            K12 = self.kernel(self.train_X, Xn)
            K22 = self.kernel(Xn, Xn)
            if K12.dim() == 2:
                K12 = K12.expand(self.output_dim, n, b)
                K22 = K22.expand(self.output_dim, b, b)
            noise_var = (2.0 * self.raw_log_noise_std).exp()
            V = torch.linalg.solve_triangular(L, K12, upper=False)  # [p, N, B]
            S = K22 - V.transpose(-1, -2) @ V
            S.diagonal(dim1=-2, dim2=-1).add_((noise_var + jit)[:, None])
            L22, info = torch.linalg.cholesky_ex(S)
            d_all = torch.cat([L.diagonal(dim1=-2, dim2=-1), L22.diagonal(dim1=-2, dim2=-1)], -1)
            ratio = (K22.diagonal(dim1=-2, dim2=-1).amax(-1) + noise_var + jit).clamp_min(
                (L.diagonal(dim1=-2, dim2=-1) ** 2).amax(-1)) / d_all.square().amin(-1)
            if (
                bool((info != 0).any())
                or not torch.isfinite(L22.diagonal(dim1=-2, dim2=-1)).all()
                or bool((ratio > self.max_condition).any())
            ):  # the new pivots collapse: refactorise with the jitter policy of set_data
                return self.set_data(torch.cat([self.train_X, Xn]), torch.cat([self.train_Y, Yn]))
            Lnew = L.new_zeros(self.output_dim, n + b, n + b)
            Lnew[:, :n, :n] = L
            Lnew[:, n:, :n] = V.transpose(-1, -2)
            Lnew[:, n:, n:] = L22
            R = torch.cat([c["R"], Rn], dim=-1)
            alpha = solve_cholesky(Lnew, R)
            if not torch.isfinite(alpha).all():
                raise ValueError("posterior weights alpha are not finite after add_data: the Gram matrix is too ill-conditioned")
        new_cache = {"L": Lnew, "alpha": alpha, "R": R, "jitter": jit, "key": c["key"], "mean_id": c["mean_id"]}
        self.train_X = torch.cat([self.train_X, Xn.detach()])
        self.train_Y = torch.cat([self.train_Y, Yn.detach()])
        self._cache = new_cache
        return self

    def predict(
        self, Xs: Tensor, include_noise: bool = False, full_cov: bool = False
    ) -> tuple[Tensor, Tensor]:
        """Posterior mean and variance, eqs. (4)-(5).

        Args:
            Xs: ``[M, d]`` test inputs (``[M]`` accepted for ``d = 1``).
            include_noise: add ``sigma_on^2`` (predictive variance of a noisy target).
            full_cov: return the posterior covariance ``[p, M, M]`` instead of the variance.

        Returns:
            ``mean [M, p]`` and ``var [M, p]`` (or ``cov [p, M, M]``), in the model dtype.
            Differentiable with respect to ``Xs`` (when ``Xs.requires_grad``); the cached factor is
            detached, so use :meth:`log_marginal_likelihood` / :meth:`lml_and_grad` for
            hyperparameter gradients.
        """
        Xs = self._as_inputs(Xs, "Xs", min_rows=0)
        with hot_path(self._flops(self.num_data, max(Xs.shape[0], 1)), blas=False):
            if not Xs.requires_grad:
                with torch.no_grad():
                    return self._predict(Xs, include_noise, full_cov)
            return self._predict(Xs, include_noise, full_cov)

    def _predict(self, Xs: Tensor, include_noise: bool, full_cov: bool) -> tuple[Tensor, Tensor]:
        c = self._ensure_cache()
        Ks = self.kernel(Xs, self.train_X)  # [p, M, N] or [M, N]
        if Ks.dim() == 2:
            Ks = Ks.expand(self.output_dim, *Ks.shape)
        mean = (Ks @ c["alpha"].unsqueeze(-1)).squeeze(-1).transpose(0, 1) + self._prior_mean(Xs)
        V = torch.linalg.solve_triangular(c["L"], Ks.transpose(-1, -2), upper=False)  # [p, N, M]
        noise_var = (2.0 * self.raw_log_noise_std.detach()).exp()
        if full_cov:
            Kss = self.kernel(Xs, Xs)
            if Kss.dim() == 2:
                Kss = Kss.expand(self.output_dim, *Kss.shape)
            cov = Kss - V.transpose(-1, -2) @ V
            if include_noise:
                cov = cov + noise_var[:, None, None] * torch.eye(Xs.shape[0], dtype=cov.dtype, device=cov.device)
            return mean, cov
        prior = self.kernel.diag(Xs)
        if prior.dim() == 1:
            prior = prior.expand(self.output_dim, -1)
        var = (prior - (V * V).sum(-2)).clamp_min(0.0).transpose(0, 1)
        if include_noise:
            var = var + noise_var
        return mean, var

    def predict_mean(self, Xs: Tensor) -> Tensor:
        """Posterior mean only, eq. (4): ``[M, p]`` in ``O(M N d)`` (no triangular solve).

        For control loops that need ``mu(x)`` but not ``sigma^2(x)``.
        """
        Xs = self._as_inputs(Xs, "Xs", min_rows=0)
        grad = Xs.requires_grad
        with torch.set_grad_enabled(grad and torch.is_grad_enabled()), hot_path(
            float(self.output_dim * max(Xs.shape[0], 1) * self.num_data * 4 * self.input_dim), blas=False
        ):
            c = self._ensure_cache()
            Ks = self.kernel(Xs, self.train_X)
            if Ks.dim() == 2:
                Ks = Ks.expand(self.output_dim, *Ks.shape)
            return (Ks @ c["alpha"].unsqueeze(-1)).squeeze(-1).transpose(0, 1) + self._prior_mean(Xs)

    def forward(self, Xs: Tensor) -> tuple[Tensor, Tensor]:
        """Same as :meth:`predict`."""
        return self.predict(Xs)

    def log_marginal_likelihood(self) -> Tensor:
        """Eq. (3) per output, ``[p]``, differentiable by autograd w.r.t. all hyperparameters."""
        if self.num_data == 0:
            raise ValueError("the GP has no training data: call set_data(X [N, d], Y [N, p]) with N >= 1 first")
        with hot_path(self._flops(self.num_data), blas=False):
            c = self._factorise(self.train_X, self.train_Y)
            lml = lml_from_factor(c["L"], c["alpha"], c["R"])
        self._check_lml(lml)
        return lml

    def lml_and_grad(self) -> tuple[Tensor, dict[str, Tensor]]:
        """Eq. (3) ``[p]`` and the analytic gradient eq. (7) of ``sum_p log p(y_p)``.

        Gradients are taken with respect to the raw parameters (``log sigma_f``, ``log l_i``,
        ``log sigma_on``: multiply by the inverse of ``theta`` for ``d/d theta``). One Cholesky
        factorisation and one ``cholesky_inverse`` per call; a parametric prior mean's gradient is
        ``alpha^T dm(X)/d phi`` (back-propagated through ``m`` only).

        Returns:
            ``(lml [p], grads)`` with ``grads[name]`` shaped like ``dict(self.named_parameters())[name]``.
        """
        if self.num_data == 0:
            raise ValueError("the GP has no training data: call set_data(X [N, d], Y [N, p]) with N >= 1 first")
        X = self.train_X
        with torch.no_grad(), hot_path(self._flops(self.num_data, grad=True), blas=False):
            c = self._factorise(X, self.train_Y)
            lml = lml_from_factor(c["L"], c["alpha"], c["R"])
            self._check_lml(lml)
            W = lml_gradient_terms(c["L"], c["alpha"])
            noise_var = (2.0 * self.raw_log_noise_std).exp()
            g_noise = noise_var * W.diagonal(dim1=-2, dim2=-1).sum(-1)
            kgrads = self.kernel.lml_gradient(X, c["K"], W)  # may overwrite W
        grads: dict[str, Tensor] = {"raw_log_noise_std": g_noise}
        for k, v in kgrads.items():
            grads[f"kernel.{k}"] = v
        if isinstance(self.mean, nn.Module):
            mparams = [(n, p) for n, p in self.mean.named_parameters() if p.requires_grad]
            if mparams:
                with torch.enable_grad():
                    m = self._prior_mean(X)  # [N, p]
                    surrogate = (c["alpha"].transpose(0, 1) * m).sum()
                    gs = torch.autograd.grad(surrogate, [p for _, p in mparams], allow_unused=True)
                for (n, p), g in zip(mparams, gs):
                    grads[f"mean.{n}"] = torch.zeros_like(p) if g is None else g
        self._cache = {
            "L": c["L"], "alpha": c["alpha"], "R": c["R"], "jitter": c["jitter"], "key": self._param_key(),
            "mean_id": id(self.mean),  # type: ignore[dict-item]
        }
        return lml, grads

    def _check_lml(self, lml: Tensor) -> None:
        if not bool(torch.isfinite(lml).all()):
            r = float(self.train_Y.abs().max())
            raise ValueError(f"log marginal likelihood is not finite ({lml.detach().tolist()}): with targets up to "
                             f"|y| = {r:.3g} the quadratic term r^T (K + noise_std^2 I)^-1 r overflows "
                             f"{self.dtype}; standardise Y (or give a prior mean) before evaluating the likelihood")

    def lml_grad(self) -> dict[str, Tensor]:
        """Analytic gradient eq. (7) of ``sum_p log p(y_p)`` w.r.t. the raw parameters (see :meth:`lml_and_grad`)."""
        return self.lml_and_grad()[1]

    def extra_repr(self) -> str:
        return f"input_dim={self.input_dim}, output_dim={self.output_dim}, num_data={self.num_data}"
