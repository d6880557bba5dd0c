"""Checkpoints, copies and leaf export/import of the LoG-GP.

Transactional ``load_state_dict`` (every buffer validated, CRC-32 checksums, tree pointers,
factors), pickling and deep copies (numpy views, generator and ctypes handles rebuilt), and
the leaf export/import of the networked scheme (paper 3 Sec. III-D).  Mixed into
:class:`rehyb_torch.loggp.LoGGP`.
"""

from __future__ import annotations

import zlib
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from ._backend import BlasThreadLimit
from .tree import _POOL

if TYPE_CHECKING:
    from .model import LoGGP

__all__ = ["StateMixin"]


class StateMixin:
    """state_dict save/validate/load, pickle/deepcopy and ``export_leaf``/``import_leaf``."""

    # ------------------------------------------------------------------------------------------
    # state dict
    # ------------------------------------------------------------------------------------------
    # its _load_from_state_dict validates the whole checkpoint itself (capacity-dependent shapes,
    # checksum, tree pointers): the generic pre-check of rehyb_torch.gp._state skips it
    _state_validated_by_module = True

    def _checksum_names(self) -> list[str]:
        return [k for k in self._buffers if k != "checksum"]

    @staticmethod
    def _crc(t: Tensor) -> int:
        arr = t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy()
        return zlib.crc32(arr) & 0x7FFFFFFF

    def _save_to_state_dict(self, destination: Any, prefix: str, keep_vars: bool) -> None:
        self.rng_state.copy_(self._gen.get_state())
        # CRC-32 of every buffer: a checkpoint with flipped bytes is rejected at load
        self.checksum.copy_(torch.tensor([self._crc(self._buffers[k]) for k in self._checksum_names()], dtype=torch.int64))
        super()._save_to_state_dict(destination, prefix, keep_vars)

    def _load_from_state_dict(self, state_dict: Any, prefix: str, local_metadata: Any, strict: bool, missing_keys: list[str], unexpected_keys: list[str], error_msgs: list[str]) -> None:
        """Transactional load: every buffer of the checkpoint is validated (names, dtypes, shapes,
        finiteness, checksum, counters, tree pointers consistent and acyclic, factors consistent
        with the targets) before anything is replaced; on any failure a ``ValueError`` is raised
        and the model is bit-identical to before."""
        new = self._validated_state(state_dict, prefix)
        with torch.no_grad():
            for k, t in new.items():
                self._buffers[k] = t
        self._reattach()
        for k in state_dict:
            if k.startswith(prefix) and k[len(prefix) :] not in self._buffers and "." not in k[len(prefix) :]:
                unexpected_keys.append(k)

    def _validated_state(self, state_dict: Any, prefix: str) -> dict[str, Tensor]:
        """Checked copies (model dtype/device) of the buffers in ``state_dict``; raises ValueError."""
        d, p, nb = self.input_dim, self.output_dim, self.n_bar
        names = list(self._buffers)
        got: dict[str, Tensor] = {}
        for k in names:
            key = prefix + k
            if key not in state_dict:
                if k == "checksum":  # checkpoints written before checksums existed
                    continue
                if k == "hyper_pend":  # written before hyper_spread existed: nothing pending
                    got[k] = torch.zeros_like(self._buffers[k])
                    continue
                raise ValueError(f"state_dict is not a complete LoGGP checkpoint: missing {key!r}")
            v = state_dict[key]
            if not isinstance(v, Tensor):
                raise ValueError(f"state_dict[{key!r}] must be a tensor, got {type(v).__name__}")  # noqa: TRY004 - the project's bad-input contract is ValueError
            got[k] = v.detach()
        if "meta" in got and got["meta"].numel() in (4, 5):  # older checkpoints: no refused counter / growth / pending step
            got["meta"] = torch.cat([got["meta"].reshape(-1), got["meta"].new_zeros(10 - got["meta"].numel())])
        if "checksum" in got:
            ref = got["checksum"].reshape(-1).tolist()
            cks = [k for k in names if k != "checksum" and prefix + k in state_dict]
            if len(ref) != len(cks):
                raise ValueError(f"corrupted LoGGP checkpoint: checksum has {len(ref)} entries, expected {len(cks)}")
            raw = {k: state_dict[prefix + k] for k in cks}
            bad = [k for k, c in zip(cks, ref) if self._crc(raw[k]) != c]
            if bad:
                raise ValueError(f"corrupted LoGGP checkpoint: checksum mismatch in {bad[:5]}")
        X = got["X"]
        if X.ndim != 3 or tuple(X.shape[1:]) != (nb, d) or got["Y"].ndim != 3 or tuple(got["Y"].shape[2:]) != (p,):
            raise ValueError(
                f"state_dict is for n_bar={X.shape[1] if X.ndim == 3 else '?'}, input_dim={X.shape[2] if X.ndim == 3 else '?'}, "
                f"output_dim={got['Y'].shape[2] if got['Y'].ndim == 3 else '?'}; this model has n_bar={nb}, input_dim={d}, output_dim={p}"
            )
        S = int(X.shape[0])
        if S < 1:
            raise ValueError("corrupted LoGGP checkpoint: zero slot capacity")
        shapes = {**self._slot_shapes(S), **self._node_shapes(S)}
        fixed = {"meta": (10,), "hyper_pend": (3, d + 2), "rng_idx": (1,), "rng_pool": (_POOL,), "init_log_ls": (p, d), "init_log_sf": (p,), "init_log_sn": (p,), "theta_lo": (p, d + 2), "theta_hi": (p, d + 2), "checksum": (len(names) - 1,), "rng_state": tuple(self.rng_state.shape)}
        dev = self.X.device
        out: dict[str, Tensor] = {}
        for k, v in got.items():
            shp = shapes[k][0] if k in shapes else fixed[k]
            if tuple(v.shape) != tuple(shp):
                raise ValueError(f"corrupted LoGGP checkpoint: {prefix + k} has shape {tuple(v.shape)}, expected {tuple(shp)}")
            want = self._buffers[k].dtype
            if want.is_floating_point:
                if not v.dtype.is_floating_point:
                    raise ValueError(f"corrupted LoGGP checkpoint: {prefix + k} must be floating, got {v.dtype}")
                if not bool(torch.isfinite(v).all()):
                    raise ValueError(f"corrupted LoGGP checkpoint: {prefix + k} contains NaN or inf")
                out[k] = v.to(device=dev, dtype=want).clone()
            else:
                if v.dtype.is_floating_point or v.dtype.is_complex or v.dtype == torch.bool:
                    raise ValueError(f"corrupted LoGGP checkpoint: {prefix + k} must be an integer tensor, got {v.dtype}")
                out[k] = v.to(device=dev if k != "rng_state" else v.device, dtype=want).clone()
        try:
            torch.Generator().set_state(out["rng_state"].cpu())
        except Exception as e:
            raise ValueError(f"corrupted LoGGP checkpoint: invalid rng_state ({e})") from e
        # tolerances follow the precision the checkpoint was computed in
        self._check_tree(out, S, both64=got["X"].dtype == torch.float64 and self.X.dtype == torch.float64)
        return out

    def _check_tree(self, b: dict[str, Tensor], S: int, both64: bool = True) -> None:
        """Counters, pointers (acyclic, consistent), counts, caches and factors of a checkpoint."""
        nb, d = self.n_bar, self.input_dim
        meta = b["meta"].cpu().tolist()
        nn_, ns, N, disc, refu, g_target, g_next, pend_s, pend_i, pend_node = meta
        if pend_s != 0 and not (1 <= pend_s <= ns and 0 <= pend_i < self.output_dim and 0 <= pend_node < nn_):
            raise ValueError(f"corrupted LoGGP checkpoint: inconsistent pending hyperparameter step meta={meta}")
        if g_target != 0 and not (S < g_target and 0 <= g_next < g_target and (self.max_leaves is None or g_target <= self.max_leaves)):
            raise ValueError(f"corrupted LoGGP checkpoint: inconsistent growth state meta={meta} for capacity {S}")
        if not (1 <= nn_ <= 2 * S and nn_ % 2 == 1 and ns == (nn_ + 1) // 2 and ns <= S and N >= 0 and disc >= 0 and refu >= 0):
            raise ValueError(f"corrupted LoGGP checkpoint: inconsistent counters meta={meta} for capacity {S}")
        ri = int(b["rng_idx"][0])
        if not 0 <= ri <= _POOL:
            raise ValueError(f"corrupted LoGGP checkpoint: rng_idx={ri} outside [0, {_POOL}]")
        ch = b["child"][:nn_].cpu().tolist()
        par = b["parent"][:nn_].cpu().tolist()
        nslot = b["node_slot"][:nn_].cpu().tolist()
        slot_node = b["slot_node"][:ns].cpu().tolist()
        sdim = b["split_dim"][:nn_].cpu().tolist()
        ov = b["overlap"][:nn_].cpu().tolist()
        cnt = b["count"][:ns].cpu().tolist()
        leaves = self._check_pointers([c[0] for c in ch], [c[1] for c in ch], par, sdim, ov, d, "corrupted LoGGP checkpoint")
        if any(ch[v][0] >= 0 and nslot[v] != -1 for v in range(nn_)):
            raise ValueError("corrupted LoGGP checkpoint: an inner node has a slot")
        if len(leaves) != ns:
            raise ValueError(f"corrupted LoGGP checkpoint: {len(leaves)} leaves but {ns} slots in use")
        used = set()
        for v in leaves:
            sl = nslot[v]
            if not (0 <= sl < ns) or sl in used or slot_node[sl] != v:
                raise ValueError(f"corrupted LoGGP checkpoint: leaf {v} has an invalid slot {sl}")
            used.add(sl)
        if any(not (0 <= c <= nb) for c in cnt) or sum(cnt) != N:
            raise ValueError(f"corrupted LoGGP checkpoint: leaf counts outside [0, n_bar] or not summing to N={N}")
        # derived caches must match the log-hyperparameters
        ls, sf, sn = b["log_ls"][:ns], b["log_sf"][:ns], b["log_sn"][:ns]
        tol = 1e-10 if both64 else 1e-5
        for name, ref in (("inv_ls", torch.exp(-ls)), ("sf2", torch.exp(2 * sf)), ("sn2", torch.exp(2 * sn)), ("nhil2", -0.5 * torch.exp(-2 * ls))):
            if not torch.allclose(b[name][:ns], ref, rtol=tol, atol=0.0):
                raise ValueError(f"corrupted LoGGP checkpoint: {name} does not match the log-hyperparameters")
        # factors: positive diagonal, L[0, 0]^2 = sigma_f^2 + sigma_n^2 and L z = y per leaf
        Lf, z, Y = b["L"][:ns], b["z"][:ns], b["Y"][:ns]
        n_t = b["count"][:ns].to(Lf.device)
        ar = torch.arange(nb, device=Lf.device)
        mask = (ar[None, :] < n_t[:, None]).to(Lf.dtype)  # [ns, nb]
        diag = torch.diagonal(Lf, dim1=-2, dim2=-1)  # [ns, p, nb]
        if bool(((diag <= 0) & (mask[:, None, :] > 0)).any()):
            raise ValueError("corrupted LoGGP checkpoint: a Cholesky factor has a non-positive diagonal")
        has = n_t > 0
        if bool(has.any()):
            l00 = Lf[has][:, :, 0, 0] ** 2
            if not torch.allclose(l00, (b["sf2"][:ns] + b["sn2"][:ns])[has], rtol=max(tol, 1e-8), atol=0.0):
                raise ValueError("corrupted LoGGP checkpoint: factors do not match the hyperparameters")
        Lm = torch.tril(Lf) * mask[:, None, :, None] * mask[:, None, None, :]
        zm = z * mask[:, None, :]
        lhs = (Lm @ zm.unsqueeze(-1)).squeeze(-1)  # [ns, p, nb]
        rhs = Y.transpose(1, 2) * mask[:, None, :]
        scale = Y.abs().amax() + 1.0
        if bool(((lhs - rhs).abs() > (1e-6 if tol < 1e-9 else 1e-2) * scale).any()):
            raise ValueError("corrupted LoGGP checkpoint: factors L and z do not reproduce the targets Y")

    # ------------------------------------------------------------------------------------------
    # copy / pickle: the numpy views, the generator and ctypes handles are rebuilt
    # ------------------------------------------------------------------------------------------
    _TRANSIENT = ("_a", "_be", "_xp", "_gen", "_kf_cache", "_kf", "_kf_ok", "_th0", "_th_lo", "_th_hi", "_st", "_mig", "_release", "_cl", "_cr", "_sd", "_sv", "_ov", "_ns", "_cnt", "_par", "_nl", "_blas")

    def __getstate__(self) -> dict[str, Any]:
        self.rng_state.copy_(self._gen.get_state())
        st = {k: v for k, v in self.__dict__.items() if k not in self._TRANSIENT}
        st["_blas_threads"] = self._blas.threads
        return st

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        threads = state.pop("_blas_threads", 1)
        super().__setstate__(state)
        self._blas = BlasThreadLimit(threads)
        self._gen = torch.Generator(device="cpu")
        self._reattach()

    def _reattach(self) -> None:
        """Generator state, backend views and routing mirrors from the buffers."""
        self._gen.set_state(self.rng_state.cpu().clone())
        self._refresh()
        self._rebuild_lists()

    @staticmethod
    def _post_load(module: LoGGP, incompatible: Any) -> None:
        module._reattach()

    # ------------------------------------------------------------------------------------------
    # public: leaf export / import (networked scheme, paper 3 Sec. III-D)
    # ------------------------------------------------------------------------------------------
    def _check_leaf(self, leaf_id: int) -> int:
        nn_ = int(self._a["meta"][0])
        if not isinstance(leaf_id, (int, np.integer)) or not (0 <= int(leaf_id) < nn_) or int(self._a["child"][int(leaf_id), 0]) >= 0:
            raise ValueError(f"leaf_id must be the id of a leaf (see leaf_ids()), got {leaf_id!r}")
        return int(self._a["node_slot"][int(leaf_id)])

    def export_leaf(self, leaf_id: int) -> dict[str, Tensor]:
        """Copy of one leaf's data and state.

        Returns:
            ``{"X": [n, d], "Y": [n, p], "log_lengthscale": [p, d], "log_signal_std": [p],
            "log_noise_std": [p], "L": [p, n, n] (lower), "z": [p, n], "rprop_step": [p, d + 2],
            "rprop_prev": [p, d + 2]}`` (tensors on the model's device and dtype).
        """
        s = self._check_leaf(leaf_id)
        n = int(self._a["count"][s])
        return {
            "X": self.X[s, :n].clone(),
            "Y": self.Y[s, :n].clone(),
            "log_lengthscale": self.log_ls[s].clone(),
            "log_signal_std": self.log_sf[s].clone(),
            "log_noise_std": self.log_sn[s].clone(),
            "L": torch.tril(self.L[s, :, :n, :n]).clone(),
            "z": self.z[s, :, :n].clone(),
            "rprop_step": self.rp_step[s].clone(),
            "rprop_prev": self.rp_prev[s].clone(),
        }

    def import_leaf(self, leaf_id: int, data: dict[str, Tensor]) -> None:
        """Replace the data (and optionally hyperparameters) of leaf ``leaf_id``.

        ``data`` needs ``"X" [n, d]`` and ``"Y" [n, p]`` with n <= n_bar; ``"log_lengthscale"``,
        ``"log_signal_std"``, ``"log_noise_std"``, ``"rprop_step"``, ``"rprop_prev"`` are optional
        (default: keep the leaf's).  The factor is recomputed from X, Y (``"L"``/``"z"`` in
        ``data`` are ignored), so an import can never install an inconsistent factor.  On any
        error the leaf is unchanged.
        """
        s = self._check_leaf(leaf_id)
        if not isinstance(data, dict) or "X" not in data or "Y" not in data:
            raise ValueError("data must be a dict with at least 'X' [n, d] and 'Y' [n, p]")
        d, p = self.input_dim, self.output_dim
        X = torch.as_tensor(data["X"], dtype=self.X.dtype, device=self.X.device)
        Y = torch.as_tensor(data["Y"], dtype=self.X.dtype, device=self.X.device)
        if X.ndim != 2 or X.shape[1] != d or X.shape[0] > self.n_bar:
            raise ValueError(f"data['X'] must have shape [n, {d}] with n <= n_bar={self.n_bar}, got {tuple(X.shape)}")
        n = X.shape[0]
        if tuple(Y.shape) != (n, p):
            raise ValueError(f"data['Y'] must have shape [{n}, {p}], got {tuple(Y.shape)}")
        shapes = {"log_lengthscale": (p, d), "log_signal_std": (p,), "log_noise_std": (p,), "rprop_step": (p, d + 2), "rprop_prev": (p, d + 2)}
        extra = {}
        for k, shp in shapes.items():
            if k in data:
                t = torch.as_tensor(data[k], dtype=self.X.dtype, device=self.X.device)
                if tuple(t.shape) != shp:
                    raise ValueError(f"data[{k!r}] must have shape {list(shp)}, got {tuple(t.shape)}")
                extra[k] = t
        for k, t in (("X", X), ("Y", Y), *extra.items()):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"data[{k!r}] contains NaN or inf")
        names = {"log_lengthscale": "log_ls", "log_signal_std": "log_sf", "log_noise_std": "log_sn", "rprop_step": "rp_step", "rprop_prev": "rp_prev"}
        backup = {k: getattr(self, k)[s].clone() for k in ("X", "Y", "L", "z", "count", "log_ls", "log_sf", "log_sn", "rp_step", "rp_prev", "inv_ls", "sf2", "sn2", "nhil2")}
        with torch.no_grad():
            self.X[s, :n] = X
            self.Y[s, :n] = Y
            self.count[s] = n
            for k, t in extra.items():
                getattr(self, names[k])[s] = t
        self._sync_derived(s)
        self._cnt[s] = n
        if not self._refactor(s):
            with torch.no_grad():
                for k, t in backup.items():
                    getattr(self, k)[s] = t
            self._cnt[s] = int(backup["count"])
            raise ValueError("imported leaf data give a kernel matrix that is not positive definite")
        old_n = int(backup["count"])
        self._a["meta"][2] += n - old_n
        self._grow_step([s], progress=False)  # a growth in progress copies the new leaf too
