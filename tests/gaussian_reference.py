"""A NumPy renderer of Gaussian splats written from the 3DGS paper's equations
(Kerbl et al. 2023, eqs. 2-3; EWA, Zwicker et al. 2001) and the reference
rasteriser's constants, for the tests of render/gaussians.py: one Gaussian at a
time in depth order over the pixels of its 3-sigma ellipse."""
import numpy as np

from taichi_splat.captures import quaternion_matrices, sh_colors


def render_reference(cap, camera, width, height, background=(1.0, 1.0, 1.0)):
    """(H, W, 3) float image, row 0 the top, of a captures.Capture seen by a render.Camera."""
    f, r, u = camera.basis()
    w = np.stack([r, u, f])                                   # world -> camera rows
    tx, ty = camera.tan_half_fov(width / height)
    fx, fy = 0.5 * width / tx, 0.5 * height / ty
    t = (cap.positions - camera.position) @ w.T
    rot = quaternion_matrices(cap.quaternions)
    s = cap.scales
    if s.shape[1] == 2:
        s = np.concatenate([s, np.zeros((len(s), 1))], axis=1)
    sigma = rot @ (s[:, :, None] ** 2 * np.eye(3)) @ rot.transpose(0, 2, 1)
    view = cap.positions - camera.position
    colors = sh_colors(cap.sh(), view / np.linalg.norm(view, axis=1, keepdims=True))
    opacity = cap.opacity
    img = np.zeros((height, width, 3))
    trans = np.ones((height, width))
    done = np.zeros((height, width), bool)
    ys, xs = np.mgrid[0:height, 0:width]
    for i in np.argsort(t[:, 2], kind="stable"):
        tz = t[i, 2]
        if tz <= camera.near:
            continue
        lx, ly = 1.3 * tx, 1.3 * ty
        cx, cy = np.clip(t[i, 0] / tz, -lx, lx) * tz, np.clip(t[i, 1] / tz, -ly, ly) * tz
        jac = np.array([[fx / tz, 0, -fx * cx / tz ** 2], [0, fy / tz, -fy * cy / tz ** 2]])
        cov = jac @ w @ sigma[i] @ w.T @ jac.T + 0.3 * np.eye(2)
        det = np.linalg.det(cov)
        if det <= 0:
            continue
        conic = np.linalg.inv(cov)
        rx, ry = 3.0 * np.sqrt(cov[0, 0]) + 1, 3.0 * np.sqrt(cov[1, 1]) + 1  # (a pixel more than the 3-sigma box)
        mx = fx * t[i, 0] / tz + 0.5 * width - 0.5          # pixel centres at integers, x right
        my = fy * t[i, 1] / tz + 0.5 * height - 0.5         # y up (row 0 the bottom)
        x0, x1 = int(max(np.floor(mx - rx), 0)), int(min(np.ceil(mx + rx) + 1, width))
        y0, y1 = int(max(np.floor(my - ry), 0)), int(min(np.ceil(my + ry) + 1, height))
        if x0 >= x1 or y0 >= y1:
            continue
        px, py = xs[y0:y1, x0:x1], ys[y0:y1, x0:x1]
        d = np.stack([mx - px, my - py], -1)
        power = -0.5 * np.einsum("...i,ij,...j->...", d, conic, d)
        alpha = np.minimum(0.99, opacity[i] * np.exp(power))
        alpha[power < -4.5] = 0.0                       # cut at the 3-sigma ellipse
        sl = (slice(y0, y1), slice(x0, x1))
        live = (alpha >= 1.0 / 255.0) & ~done[sl]
        test = trans[sl] * (1 - alpha)
        stop = live & (test < 1e-4)
        done[sl] |= stop
        add = live & ~stop
        img[sl][add] += (trans[sl] * alpha)[add][:, None] * colors[i]
        trans[sl][add] = test[add]
    img += trans[:, :, None] * np.asarray(background)
    return np.clip(img[::-1], 0.0, 1.0)               # row 0 the top
