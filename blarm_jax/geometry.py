"""Numpy geometry shared by the readers, writers, renderer, data generator, inference and evaluation.

Rigid transforms are pairs `(rot (...,3,3), trans (...,3))` acting as x -> R x + t. The network's own math (jnp,
differentiable) is in `ops/`; this module is float64 numpy for the code around it.
"""

from __future__ import annotations

import numpy as np

from blarm_jax.errors import UserError


# ----------------------------------------------------------------------------------------------- rigid algebra


def compose(rot_a: np.ndarray, trans_a: np.ndarray, rot_b: np.ndarray,
            trans_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(A o B)(x) = R_a (R_b x + t_b) + t_a, over matching leading axes."""
  return rot_a @ rot_b, np.einsum("...ij,...j->...i", rot_a, trans_b) + trans_a


def invert(rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The inverse rigid transform x -> R^T (x - t)."""
  rot_t = np.swapaxes(rot, -1, -2)
  return rot_t, -np.einsum("...ij,...j->...i", rot_t, trans)


def world_from_relative(rot_xJ: np.ndarray, trans_xJ: np.ndarray
                        ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
  """Root-relative transforms (..., J) -> (root (...), world bones (..., J-1)) with world_i = root o rel_i."""
  root_rot, root_trans = rot_xJ[..., 0, :, :], trans_xJ[..., 0, :]
  world_rot, world_trans = compose(root_rot[..., None, :, :], root_trans[..., None, :], rot_xJ[..., 1:, :, :],
                                   trans_xJ[..., 1:, :])
  return (root_rot, root_trans), (world_rot, world_trans)


def unnormalize_transforms(rot_Nx3x3: np.ndarray, trans_Nx3: np.ndarray, center_3: np.ndarray,
                           scale: float) -> tuple[np.ndarray, np.ndarray]:
  """Transforms x -> R x + t of the normalized frame (x_n = (x - c) s) in input coordinates: t' = t/s + c - R c."""
  rot = np.asarray(rot_Nx3x3, np.float64)
  center = np.asarray(center_3, np.float64)
  trans = np.asarray(trans_Nx3, np.float64) / scale + center - np.einsum("...ij,j->...i", rot, center)
  return rot, trans


# ----------------------------------------------------------------------------------------------- rotations


def nearest_rotation(mat_Nx3x3: np.ndarray) -> np.ndarray:
  """The closest rotation (Frobenius norm) to each 3x3 matrix, by SVD with the determinant fixed to +1."""
  u, _, vt = np.linalg.svd(np.asarray(mat_Nx3x3, dtype=np.float64))
  det = np.linalg.det(u @ vt)
  u[..., :, 2] *= np.where(det < 0, -1.0, 1.0)[..., None]
  return u @ vt


def rotation_to_quaternion(rot_Nx3x3: np.ndarray) -> np.ndarray:
  """Unit quaternions (x, y, z, w), glTF's order, of rotation matrices (Shepperd's method: stable everywhere)."""
  r = np.asarray(rot_Nx3x3, dtype=np.float64)
  m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
  trace = m00 + m11 + m22
  # Four candidate formulas, each divided by its own largest component; pick the best conditioned per matrix.
  cand = np.stack([
      np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1], 1 + trace], -1),
      np.stack([1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0], r[..., 2, 1] - r[..., 1, 2]], -1),
      np.stack([r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1], r[..., 0, 2] - r[..., 2, 0]], -1),
      np.stack([r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22, r[..., 1, 0] - r[..., 0, 1]], -1),
  ], axis=-2)
  pick = np.argmax(np.stack([trace, m00, m11, m22], -1), axis=-1)
  q = np.take_along_axis(cand, pick[..., None, None], axis=-2)[..., 0, :]
  q /= np.linalg.norm(q, axis=-1, keepdims=True)
  return q * np.where(q[..., 3:] < 0, -1.0, 1.0)


def normalize_quaternions(quat_Nx4: np.ndarray) -> np.ndarray:
  """(x, y, z, w) quaternions scaled to unit length; a (nearly) zero one becomes the identity (0, 0, 0, 1)."""
  q = np.asarray(quat_Nx4, dtype=np.float64)
  norm = np.linalg.norm(q, axis=-1, keepdims=True)
  identity = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), q.shape)
  return np.where(norm > 1e-12, q / np.maximum(norm, 1e-12), identity)


def sign_continuous(quat_TxNx4: np.ndarray) -> np.ndarray:
  """Flips quaternion signs along time so consecutive keys lie in one hemisphere (slerp takes the short way)."""
  q = np.array(quat_TxNx4, dtype=np.float64)
  for t in range(1, q.shape[0]):
    flip = np.sum(q[t] * q[t - 1], axis=-1) < 0
    q[t][flip] *= -1.0
  return q


def quaternion_to_rotation(quat_Nx4: np.ndarray) -> np.ndarray:
  """Rotation matrices of (x, y, z, w) quaternions, normalized first (`normalize_quaternions`)."""
  x, y, z, w = np.moveaxis(normalize_quaternions(quat_Nx4), -1, 0)
  return np.stack([
      np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
      np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
      np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
  ], axis=-2)


def so3_exp(omega_Nx3: np.ndarray) -> np.ndarray:
  """Rodrigues' formula, with its Taylor form near angle 0."""
  theta = np.linalg.norm(omega_Nx3, axis=-1)
  k = np.zeros(omega_Nx3.shape[:-1] + (3, 3))
  k[..., 0, 1], k[..., 0, 2] = -omega_Nx3[..., 2], omega_Nx3[..., 1]
  k[..., 1, 0], k[..., 1, 2] = omega_Nx3[..., 2], -omega_Nx3[..., 0]
  k[..., 2, 0], k[..., 2, 1] = -omega_Nx3[..., 1], omega_Nx3[..., 0]
  small = theta < 1e-8
  safe = np.where(small, 1.0, theta)
  a = np.where(small, 1.0 - theta ** 2 / 6, np.sin(safe) / safe)
  b = np.where(small, 0.5 - theta ** 2 / 24, (1 - np.cos(safe)) / safe ** 2)
  return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


# ----------------------------------------------------------------------------------------------- skinning


def blend_world(world_rot_TxKx3x3: np.ndarray, world_trans_TxKx3: np.ndarray, weights_VxK: np.ndarray,
                verts_Vx3: np.ndarray) -> np.ndarray:
  """Exact linear blend skinning in float64: x'_tv = sum_k w_vk (R_tk x_v + t_tk)."""
  rot = np.asarray(world_rot_TxKx3x3, dtype=np.float64)
  trans = np.asarray(world_trans_TxKx3, dtype=np.float64)
  w = np.asarray(weights_VxK, dtype=np.float64)
  x = np.asarray(verts_Vx3, dtype=np.float64)
  out_TxVx3 = np.empty((rot.shape[0], x.shape[0], 3))
  for t in range(rot.shape[0]):
    # (w @ R_flat) gives the per-vertex blended 3x3 and translation: K-fold cheaper than blending positions.
    blended_rot_Vx3x3 = (w @ rot[t].reshape(-1, 9)).reshape(-1, 3, 3)
    out_TxVx3[t] = np.einsum("vij,vj->vi", blended_rot_Vx3x3, x) + w @ trans[t]
  return out_TxVx3


# ----------------------------------------------------------------------------------------------- surfaces


def vertex_normal_sums(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray) -> np.ndarray:
  """Per vertex, the sum of its faces' cross products `(..., V, 3)`, added in face order.

  A cross product's length is twice its face's area, so the sum weights each face by its area. Leading axes
  (frames) are allowed. The cross products are in the vertices' float type (float64 for integer vertices): the
  renderer's float32 vertices give its float32 normal buffers; `vertex_normals` works in float64.
  """
  verts = np.asarray(verts_Vx3)
  verts = verts if np.issubdtype(verts.dtype, np.floating) else verts.astype(np.float64)
  faces_Fx3 = np.asarray(faces_Fx3, dtype=np.int64)
  num_verts, num_faces = verts.shape[-2], faces_Fx3.shape[0]
  corners = np.take(verts, faces_Fx3.reshape(-1), axis=-2).reshape(verts.shape[:-2] + faces_Fx3.shape + (3,))
  cross = np.cross(corners[..., 1, :] - corners[..., 0, :], corners[..., 2, :] - corners[..., 0, :])
  cross_BxFx3 = cross.reshape((int(np.prod(verts.shape[:-2])), num_faces, 3))
  index = faces_Fx3.reshape(-1)
  sums_BxVx3 = np.empty((cross_BxFx3.shape[0], num_verts, 3), dtype=cross.dtype)
  for b, cross_Fx3 in enumerate(cross_BxFx3):
    for axis in range(3):
      sums_BxVx3[b, :, axis] = np.bincount(index, weights=np.repeat(cross_Fx3[:, axis], 3), minlength=num_verts)
  return sums_BxVx3.reshape(verts.shape[:-2] + (num_verts, 3))


def vertex_normals(verts_Vx3: np.ndarray, faces_Fx3: np.ndarray, *, fallback: str | None = None) -> np.ndarray:
  """Area-weighted unit vertex normals `(..., V, 3)` float64: `vertex_normal_sums`, normalized.

  A vertex on no face, or only on degenerate ones, has no normal. With `fallback=None` it gets zero (where its
  sum is zero); with `fallback="z"` it gets +z (where its sum is shorter than 1e-20, too short to normalize
  reliably), so that every normal is unit, as glTF's NORMAL requires.
  """
  sums = vertex_normal_sums(np.asarray(verts_Vx3, dtype=np.float64), faces_Fx3)
  norm = np.linalg.norm(sums, axis=-1, keepdims=True)
  if fallback is None:
    return np.where(norm > 0, sums / np.where(norm > 0, norm, 1.0), 0.0)
  if fallback == "z":
    ok = norm > 1e-20
    return np.where(ok, sums / np.where(ok, norm, 1.0), np.array([0.0, 0.0, 1.0]))
  raise ValueError(f"fallback must be None or 'z', got {fallback!r}")


# ----------------------------------------------------------------------------------------------- normalization


def unit_box_transform(verts_Vx3: np.ndarray) -> tuple[np.ndarray, float]:
  """The paper's normalization: center the bounding box at the origin, longest side 1.

  Returns `(center_3, scale)` so that `normalized = (verts - center) * scale`; the same transform is applied to
  every frame of a sequence. A degenerate (zero-size) box gets scale 1.
  """
  verts_Vx3 = np.asarray(verts_Vx3, dtype=np.float64)
  lo, hi = verts_Vx3.min(axis=0), verts_Vx3.max(axis=0)
  center_3 = (lo + hi) / 2.0
  extent = float((hi - lo).max())
  scale = 1.0 / extent if extent > 0 else 1.0
  return center_3.astype(np.float32), scale


# ----------------------------------------------------------------------------------------------- frames in time


def window_starts(num_frames: int, max_frames: int) -> list[int]:
  """Starts of the windows covering `num_frames` frames, consecutive windows sharing one frame."""
  if num_frames <= max_frames:
    return [0]
  stride = max_frames - 1
  return [w * stride for w in range(-(-(num_frames - 1) // stride))]


def strided_window_starts(num_frames: int, window: int, stride: int, *, first_frame: int = 0,
                          max_windows: int | None = None) -> list[int]:
  """Starts of whole `window`-frame cuts every `stride` frames from `first_frame`, at most `max_windows` of them.

  The cuts of a dataset or a benchmark, unlike `window_starts` (the model's windows, which share a frame so that
  their motions compose). From frame 0, a sequence no longer than a window gives one window (padded by its user:
  `pad_frames`); from a later frame only whole windows count, so a short sequence gives none.
  """
  if first_frame == 0 and num_frames <= window:
    return [0]
  starts = list(range(first_frame, num_frames - window + 1, stride))
  return starts if max_windows is None else starts[:max_windows]


def pad_frames(frames_Tx: np.ndarray, length: int) -> np.ndarray:
  """The frames, then the last one repeated up to `length` frames (unchanged when already that long).

  Any rows along the first axis: `features` pads a short batch of examples the same way.
  """
  frames_Tx = np.asarray(frames_Tx)
  missing = length - frames_Tx.shape[0]
  if missing <= 0:
    return frames_Tx
  return np.concatenate([frames_Tx, np.repeat(frames_Tx[-1:], missing, axis=0)])


# ----------------------------------------------------------------------------------------------- least-squares fits


def rigid_fit(source_Nx3: np.ndarray, target_TxNx3: np.ndarray,
              weights_N: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
  """Weighted least-squares rigid motions (Kabsch) taking `source` to each frame of `target`.

  Returns (rotations Tx3x3, translations Tx3) minimizing sum_n w_n |R x_n + t - y_tn|^2 with det R = +1.
  """
  source_Nx3 = np.asarray(source_Nx3, np.float64)
  target_TxNx3 = np.asarray(target_TxNx3, np.float64)
  w_N = np.ones(len(source_Nx3)) if weights_N is None else np.asarray(weights_N, np.float64)
  w_N = w_N / w_N.sum()
  mu_src_3 = w_N @ source_Nx3
  mu_tgt_Tx3 = np.einsum("n,tnd->td", w_N, target_TxNx3)
  cov_Tx3x3 = np.einsum("n,ni,tnj->tij", w_N, source_Nx3 - mu_src_3, target_TxNx3 - mu_tgt_Tx3[:, None])
  return rigid_from_moments(mu_src_3, mu_tgt_Tx3, cov_Tx3x3)


def rigid_from_moments(mu_src_3: np.ndarray, mu_tgt_Tx3: np.ndarray, cov_Tx3x3: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
  """`rigid_fit` from the weighted sums it needs: the source's and each target's weighted centroids and the
  weighted cross-covariance sum_n w_n (x_n - mu_src)(y_tn - mu_tgt_t)^T (any positive scale)."""
  u, _, vt = np.linalg.svd(cov_Tx3x3)
  # The reflection fix: flip the last singular direction where V U^T would have det -1.
  sign_T = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
  sign_T = np.where(sign_T == 0, 1.0, sign_T)
  diag_Tx3 = np.stack([np.ones_like(sign_T), np.ones_like(sign_T), sign_T], axis=-1)
  rot_Tx3x3 = np.swapaxes(vt, -1, -2) @ (diag_Tx3[:, :, None] * np.swapaxes(u, -1, -2))
  trans_Tx3 = mu_tgt_Tx3 - np.einsum("tij,j->ti", rot_Tx3x3, mu_src_3)
  return rot_Tx3x3, trans_Tx3


def refit_bone_transforms(rest_verts_Vx3: np.ndarray, weights_VxK: np.ndarray, target_verts_TxVx3: np.ndarray,
                          *, gauss_newton_steps: int = 5, ridge: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
  """Per-frame rigid bone transforms for FIXED weights so that LBS matches the target vertices (least squares).

  Minimizes  sum_v || sum_k w_vk (R_k x_v + t_k) - y_v ||^2  over R_k in SO(3), t_k, frame by frame. Stacking the
  bones as an affine A (4K x 3) with rows [R_k^T; t_k^T], the residual is Phi A - Y with Phi_v = (w_vk [x_v, 1])_k,
  so the cost is tr(A^T G A) - 2 tr(A^T C) + |Y|^2 with the frame-independent G = Phi^T Phi and C = Phi^T Y:
  after one pass over the vertices every step below costs nothing in V.
  1. The linear problem over unconstrained affine bones, with a tiny ridge towards the identity so bones without
     (enough) weight stay put.
  2. Each 3x3 block projected to its nearest rotation, translations re-solved for those rotations.
  3. `gauss_newton_steps` damped Gauss-Newton steps on SO(3) x R^3 (rotation updates exp(w) R), each kept only
     when it lowers the cost.
  Data produced by LBS with rigid bones is recovered exactly (up to rounding) by step 1 whenever the bones are
  identifiable (each bone drives non-coplanar vertices); steps 2-3 make the answer rigid and optimal otherwise.

  Returns:
    `(world_rot_TxKx3x3, world_trans_TxKx3)` float64.
  """
  x = np.asarray(rest_verts_Vx3, dtype=np.float64)
  w = np.asarray(weights_VxK, dtype=np.float64)
  y = np.asarray(target_verts_TxVx3, dtype=np.float64)
  if x.ndim != 2 or x.shape[1] != 3:
    raise UserError(f"rest vertices must have shape (V, 3), got {x.shape}")
  num_v = x.shape[0]
  if w.ndim != 2 or w.shape[0] != num_v:
    raise UserError(f"weights must have shape ({num_v}, K), got {w.shape}")
  if y.ndim == 2:
    y = y[None]
  if y.ndim != 3 or y.shape[1:] != (num_v, 3):
    raise UserError(f"target vertices must have shape (T, {num_v}, 3), got {y.shape}")
  num_t, num_k = y.shape[0], w.shape[1]

  xh_Vx4 = np.concatenate([x, np.ones((num_v, 1))], axis=1)
  phi = (w[:, :, None] * xh_Vx4[:, None, :]).reshape(num_v, 4 * num_k)
  gram = phi.T @ phi
  cross_Tx4Kx3 = np.tensordot(phi.T, y, axes=(1, 1)).transpose(1, 0, 2)
  y_sq_T = np.einsum("tvc,tvc->t", y, y)

  # Step 1: the affine least squares for all frames at once.
  lam = ridge * max(float(np.trace(gram)) / (4 * num_k), 1e-30)
  prior_4Kx3 = np.tile(np.concatenate([np.eye(3), np.zeros((1, 3))]), (num_k, 1))
  affine_Tx4Kx3 = np.linalg.solve(gram + lam * np.eye(4 * num_k), cross_Tx4Kx3 + lam * prior_4Kx3)
  affine_TxKx4x3 = affine_Tx4Kx3.reshape(num_t, num_k, 4, 3)
  rot = nearest_rotation(np.swapaxes(affine_TxKx4x3[:, :, :3, :], -1, -2))

  # Step 2: translations (rows 4k+3) for fixed rotation rows: G_tt t = C_t - G_tr A_r.
  t_rows = np.arange(num_k) * 4 + 3
  r_rows = np.setdiff1d(np.arange(4 * num_k), t_rows)
  g_tt = gram[np.ix_(t_rows, t_rows)]
  lam_t = ridge * max(float(np.trace(g_tt)) / num_k, 1e-30)
  rot_rows_Tx3Kx3 = np.swapaxes(rot, -1, -2).reshape(num_t, 3 * num_k, 3)
  rhs = cross_Tx4Kx3[:, t_rows] - np.einsum("ab,tbc->tac", gram[np.ix_(t_rows, r_rows)], rot_rows_Tx3Kx3)
  trans = np.linalg.solve(g_tt + lam_t * np.eye(num_k), rhs)

  def stack(rot_Kx3x3: np.ndarray, trans_Kx3: np.ndarray) -> np.ndarray:
    return np.concatenate([np.swapaxes(rot_Kx3x3, -1, -2), trans_Kx3[:, None, :]], axis=1).reshape(4 * num_k, 3)

  # d(A)/d(delta): rotation part  d(R_k^T) = -R_k^T [w]_x,  translation part  d(t_k) = tau.
  basis_3x3x3 = np.zeros((3, 3, 3))  # [e_i]_x
  basis_3x3x3[0, 1, 2], basis_3x3x3[0, 2, 1] = -1, 1
  basis_3x3x3[1, 0, 2], basis_3x3x3[1, 2, 0] = 1, -1
  basis_3x3x3[2, 0, 1], basis_3x3x3[2, 1, 0] = -1, 1

  for t in range(num_t):
    r_t, tr_t = rot[t], trans[t]
    a_t = stack(r_t, tr_t)
    cost = float(np.sum((gram @ a_t) * a_t) - 2 * np.sum(a_t * cross_Tx4Kx3[t]) + y_sq_T[t])
    damping = 1e-6
    for _ in range(gauss_newton_steps):
      jac = np.zeros((num_k, 4, 3, num_k, 6))
      jac[np.arange(num_k), :3, :, np.arange(num_k), :3] = -np.einsum("kab,iac->kbci", r_t, basis_3x3x3)
      jac[np.arange(num_k), 3, :, np.arange(num_k), 3:] = np.eye(3)
      jac = jac.reshape(4 * num_k, 3, 6 * num_k)
      g_jac = np.tensordot(gram, jac, axes=(1, 0))  # (4K, 3, 6K)
      hess = np.tensordot(jac, g_jac, axes=([0, 1], [0, 1]))
      grad = np.tensordot(jac, gram @ a_t - cross_Tx4Kx3[t], axes=([0, 1], [0, 1]))
      scale = max(float(np.trace(hess)) / (6 * num_k), 1e-30)
      improved = False
      for _ in range(8):
        delta = -np.linalg.solve(hess + damping * scale * np.eye(6 * num_k), grad).reshape(num_k, 6)
        new_r = so3_exp(delta[:, :3]) @ r_t
        new_tr = tr_t + delta[:, 3:]
        new_a = stack(new_r, new_tr)
        new_cost = float(np.sum((gram @ new_a) * new_a) - 2 * np.sum(new_a * cross_Tx4Kx3[t]) + y_sq_T[t])
        if new_cost < cost:
          r_t, tr_t, a_t, cost = new_r, new_tr, new_a, new_cost
          damping = max(damping / 10, 1e-12)
          improved = True
          break
        damping *= 10
      if not improved:
        break
    rot[t], trans[t] = r_t, tr_t
  return rot, trans
