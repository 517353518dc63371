"""Image and BEV data augmentation whose geometry is exact (numpy float64; images via Pillow).

Pixel convention (as `polarbevdet.model.frustum`, OpenCV/nuScenes intrinsics): continuous pixel
coordinates in which integers are pixel *centres*; pixel column j covers [j - 0.5, j + 0.5). An image
augmentation is the 3x3 affine `post_T_img` acting on homogeneous pixels of the original image; the
augmented intrinsics are `post_T_img @ pix_T_cam`, and the warped image is built *from that matrix*
(output pixel p' samples the source at post_T_img⁻¹ p'), so a 3D point projected with `post_T_img @ K`
lands on the same content in the warped image. (Pillow's own coordinates put pixel centres at +0.5; the
warp converts.)

Image augmentation (BEVDet's, official_implementation_facts §2), in order: resize by `resize`
(u -> s·(u + ½) - ½), crop the window whose top-left pixel is (x0, y0) (u -> u - x0), flip horizontally
(u -> W_out - 1 - u), rotate by `rotate_deg` about the centre c = ((W_out - 1)/2, (H_out - 1)/2):
    post_T_img = T(c) · Rot(a) · T(-c) · Flip · T(-x0, -y0) · Resize(s),
    Rot(a) = [[cos a, sin a], [-sin a, cos a]] (positive a turns the content counter-clockwise on screen).
Train: resize = W_out / W_src + U(resize_jitter), bottom crop (random fraction `bottom_crop_frac` cut off),
random horizontal crop offset, flip with p = flip_prob, rotation U(rot_deg). Test: resize =
W_out / W_src + test_resize_jitter, bottom crop, centred horizontally, no flip/rotation. Unlike BEVDet the
resize scale in the matrix is exact (BEVDet rounds the resized size but keeps the unrounded factor).

BEV augmentation (BDA) is a 4x4 linear map about the BEV origin: BDA = Flip · Scale · Rot_z (flip_dx
mirrors x, flip_dy mirrors y; Scale scales x, y and z, as BEVDet). The BEV frame is
bev_T_ego = BDA · T(-c) with c the origin shift (`camera_center`), so bev_T_cam = bev_T_ego · keyego_T_cam
and GT boxes go through `transform_boxes(boxes, bev_T_ego)`: centre mapped, size scaled, yaw = direction
of the mapped heading (flip_dx: π − yaw, flip_dy: −yaw, rotation: yaw + angle), velocity mapped by the
2x2 linear part (scaled too, as BEVDet).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from polarbevdet.geometry.transforms import wrap_angle


# ----------------------------------------------------------------------------------------- image aug
@dataclass(frozen=True)
class ImageAug:
    resize: float  # scale factor of the source image
    crop_xy: tuple[int, int]  # (x0, y0): top-left corner of the output window in the resized image
    out_size: tuple[int, int]  # (H_out, W_out)
    flip: bool = False
    rotate_deg: float = 0.0

    @staticmethod
    def identity(size: tuple[int, int]) -> "ImageAug":
        return ImageAug(resize=1.0, crop_xy=(0, 0), out_size=(int(size[0]), int(size[1])))


def sample_image_aug(
    rng: np.random.Generator | None,
    *,
    src_size: tuple[int, int],
    out_size: tuple[int, int],
    cfg,
    train: bool,
) -> ImageAug:
    """Draw the augmentation of one image (`cfg` is an `AugmentConfig`; sizes are (H, W))."""
    h, w = src_size
    out_h, out_w = out_size
    random = train and cfg.image_aug
    if random:
        if rng is None:
            raise ValueError("a random generator is needed for training augmentation")
        resize = out_w / w + rng.uniform(*cfg.resize_jitter)
        new_w, new_h = int(w * resize), int(h * resize)
        y0 = int((1.0 - rng.uniform(*cfg.bottom_crop_frac)) * new_h) - out_h
        x0 = int(rng.uniform(0, max(0, new_w - out_w)))
        flip = bool(rng.uniform() < cfg.flip_prob)
        rotate = float(rng.uniform(*cfg.rot_deg))
    else:
        resize = out_w / w + cfg.test_resize_jitter
        new_w, new_h = int(w * resize), int(h * resize)
        y0 = int((1.0 - float(np.mean(cfg.bottom_crop_frac))) * new_h) - out_h
        x0 = int(max(0, new_w - out_w) / 2)
        flip, rotate = False, 0.0
    return ImageAug(resize=float(resize), crop_xy=(x0, y0), out_size=(out_h, out_w), flip=flip,
                    rotate_deg=rotate)


def _translation(tx: float, ty: float) -> np.ndarray:
    m = np.eye(3)
    m[0, 2], m[1, 2] = tx, ty
    return m


def _post_crop_matrix(aug: ImageAug) -> np.ndarray:
    """The part of post_T_img after the resize: crop, flip, rotate (3, 3)."""
    out_h, out_w = aug.out_size
    m = _translation(-aug.crop_xy[0], -aug.crop_xy[1])
    if aug.flip:
        m = np.array([[-1.0, 0.0, out_w - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ m
    if aug.rotate_deg != 0.0:
        a = math.radians(aug.rotate_deg)
        rot = np.array([[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        c = _translation((out_w - 1) / 2.0, (out_h - 1) / 2.0)
        m = c @ rot @ np.linalg.inv(c) @ m
    return m


def resize_matrix(scale: float) -> np.ndarray:
    """Pixel-centre resize u -> s·(u + ½) - ½ (3, 3): the image edges [-½, W - ½) map to [-½, s·W - ½)."""
    off = 0.5 * scale - 0.5
    return np.array([[scale, 0.0, off], [0.0, scale, off], [0.0, 0.0, 1.0]])


def image_aug_matrix(aug: ImageAug) -> np.ndarray:
    """post_T_img (3, 3): original-image pixels -> augmented-image pixels."""
    return _post_crop_matrix(aug) @ resize_matrix(aug.resize)


def warp_image(image: np.ndarray, aug: ImageAug) -> np.ndarray:
    """Apply `aug` to an image, exactly per `image_aug_matrix`.

    `image`: (H, W, 3) uint8 RGB, or a float (H, W) / (H, W, C) array (warped per channel in float32).
    Returns the same layout at (H_out, W_out). The resize is an antialiased (triangle-filter) Pillow resize
    with the exact scale (source box = resized size / resize); the crop and flip are then exact array
    slicing; a rotation is one bilinear affine resampling. Pixels that fall outside the source are 0
    (black), as BEVDet's crop/rotate. The only deviation from the ideal warp is the filter's sub-pixel
    centroid jitter of the antialiased resize (< 0.05 px).
    """
    image = np.asarray(image)
    if image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
        return _warp_pil(image, aug, mode="RGB")
    img = image.astype(np.float32)
    if img.ndim == 2:
        return _warp_pil(img, aug, mode="F")
    return np.stack([_warp_pil(img[..., c], aug, mode="F") for c in range(img.shape[2])], axis=-1)


def _warp_pil(image: np.ndarray, aug: ImageAug, *, mode: str) -> np.ndarray:
    from PIL import Image

    h, w = image.shape[:2]
    out_h, out_w = aug.out_size
    pil = Image.fromarray(np.ascontiguousarray(image))  # uint8 (H, W, 3) -> RGB, float32 (H, W) -> F
    if aug.resize != 1.0:
        new_w, new_h = max(1, int(w * aug.resize)), max(1, int(h * aug.resize))
        box = (0.0, 0.0, min(w, new_w / aug.resize), min(h, new_h / aug.resize))
        pil = pil.resize((new_w, new_h), resample=Image.Resampling.BILINEAR, box=box, reducing_gap=None)
    if aug.rotate_deg == 0.0:
        src = np.asarray(pil)
        out = np.zeros((out_h, out_w) + src.shape[2:], dtype=src.dtype)
        x0, y0 = aug.crop_xy
        sx0, sy0 = max(0, x0), max(0, y0)
        sx1, sy1 = min(src.shape[1], x0 + out_w), min(src.shape[0], y0 + out_h)
        if sx1 > sx0 and sy1 > sy0:
            out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = src[sy0:sy1, sx0:sx1]
        return out[:, ::-1].copy() if aug.flip else out
    half = _translation(0.5, 0.5)  # our pixel coordinates -> Pillow's (centres at +0.5)
    inv = half @ np.linalg.inv(_post_crop_matrix(aug)) @ np.linalg.inv(half)  # augmented -> resized, Pillow coords
    data = tuple(float(v) for v in inv[:2].reshape(-1))
    fill = (0, 0, 0) if mode == "RGB" else 0.0
    warped = pil.transform((out_w, out_h), Image.Transform.AFFINE, data=data,
                           resample=Image.Resampling.BILINEAR, fillcolor=fill)
    return np.asarray(warped).copy()


# ------------------------------------------------------------------------------------------- BEV aug
@dataclass(frozen=True)
class BDAParams:
    rot_deg: float = 0.0
    scale: float = 1.0
    flip_dx: bool = False
    flip_dy: bool = False


def sample_bda(rng: np.random.Generator | None, *, cfg, train: bool) -> BDAParams:
    """Draw a BEV augmentation (`cfg` is an `AugmentConfig`); identity when not training."""
    if not (train and cfg.bda):
        return BDAParams()
    if rng is None:
        raise ValueError("a random generator is needed for training augmentation")
    return BDAParams(rot_deg=float(rng.uniform(*cfg.bda_rot_deg)), scale=float(rng.uniform(*cfg.bda_scale)),
                     flip_dx=bool(rng.uniform() < cfg.bda_flip_dx_prob),
                     flip_dy=bool(rng.uniform() < cfg.bda_flip_dy_prob))


def bda_matrix(p: BDAParams) -> np.ndarray:
    """4x4 BDA = Flip · Scale · Rot_z (linear, about the BEV origin)."""
    a = math.radians(p.rot_deg)
    rot = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    flip = np.diag([-1.0 if p.flip_dx else 1.0, -1.0 if p.flip_dy else 1.0, 1.0])
    m = np.eye(4)
    m[:3, :3] = flip @ (p.scale * np.eye(3)) @ rot
    return m


def camera_center(keyego_T_cams: np.ndarray) -> np.ndarray:
    """Mean xy of the camera positions in the key ego frame, (N, 4, 4) -> (3,) with z = 0 (facts §9.1)."""
    c = np.zeros(3)
    c[:2] = np.asarray(keyego_T_cams, dtype=np.float64)[:, :2, 3].mean(axis=0)
    return c


def bev_T_ego_matrix(bda: BDAParams, origin: np.ndarray | None = None) -> np.ndarray:
    """bev_T_ego = BDA · T(-origin) (4, 4)."""
    shift = np.eye(4)
    if origin is not None:
        shift[:3, 3] = -np.asarray(origin, dtype=np.float64)
    return bda_matrix(bda) @ shift


def transform_boxes(boxes: np.ndarray, b_T_a: np.ndarray) -> np.ndarray:
    """Map (M, 9) boxes x, y, z, l, w, h, yaw, vx, vy from frame a to frame b.

    `b_T_a` is a 4x4 whose linear part is s·Q with Q orthogonal and keeping the z axis (rotations about z,
    mirror flips of x/y, uniform scale s, translations): any composition of origin shifts and BDA.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
    m = np.asarray(b_T_a, dtype=np.float64)
    lin = m[:3, :3]
    scale = float(np.cbrt(abs(np.linalg.det(lin))))
    out = boxes.copy()
    out[:, :3] = boxes[:, :3] @ lin.T + m[:3, 3]
    out[:, 3:6] = boxes[:, 3:6] * scale
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], axis=1) @ lin[:2, :2].T  # M, 2
    out[:, 6] = wrap_angle(np.arctan2(heading[:, 1], heading[:, 0]))
    out[:, 7:9] = boxes[:, 7:9] @ lin[:2, :2].T
    return out
