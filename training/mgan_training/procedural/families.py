"""One builder per material family (tiles, bricks, wood, stone, metals, fabric, leather, plaster, paint)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from .fields import (
    Layers,
    blur,
    cavity,
    cell_table,
    chw,
    coords,
    grid,
    hsv,
    label_values,
    lerp,
    noise_fields,
    scratch_mask,
    smoothstep,
    transpose,
    vary,
    voronoi,
)
from .materials import dielectric_f0, metal_f0


def _tiles(rng: np.random.Generator, S: int, bricks: bool = False) -> Layers:
    if bricks:
        width = rng.uniform(35.0, 90.0)
        scale = rng.uniform(0.8, 1.25)
        cell_w, cell_h = 21.5 * scale, rng.uniform(5.5, 8.0) * scale
        joint = rng.uniform(0.35, 0.7)                          # half joint width, cm
        depth = rng.uniform(0.3, 1.0)                           # mortar recess, cm
        bevel = rng.uniform(0.2, 0.6)
        bond = rng.choice(["running", "running", "third", "random"])
    else:
        shape = rng.choice(["square", "square", "subway", "plank"])
        n = int(rng.integers(2, {"square": 9, "subway": 6, "plank": 4}[shape]))
        width = rng.uniform(12.0, 50.0)
        cell_w = width / n
        cell_h = cell_w * {"square": 1.0, "subway": 0.5, "plank": 0.25}[shape]
        joint = min(rng.uniform(0.08, 0.25) * min(1.0, cell_w / 10), 0.06 * cell_h)
        depth = rng.uniform(0.08, 0.25)
        bevel = rng.uniform(0.04, 0.25) * min(1.0, cell_w / 10)
        bond = "stack" if shape == "square" and rng.random() < 0.7 else "running"
    pitch = width / S
    joint = max(joint, 1.0 * pitch)                             # at least ~2 px of grout
    nz = noise_fields(rng, S, 5, slope=1.6, fmin=2.0)
    smooth = noise_fields(rng, S, 2, slope=2.5, fmin=1.0, fmax=width / cell_h * 1.5)
    warp_amp = (0.04 if bricks else 0.03) * rng.uniform(0, 1) * cell_h
    warp = (smooth[0] * warp_amp, smooth[1] * warp_amp)

    offsets = {"stack": np.zeros(1, np.float32),
               "running": np.array([0.0, 0.5], np.float32),
               "third": np.array([0.0, 1 / 3, 2 / 3], np.float32)}.get(str(bond))
    if offsets is None:                                          # random bond
        offsets = rng.random(64, dtype=np.float32)
    d, row, col, fu, fv = grid(S, width, cell_w, cell_h, offsets, warp)
    cell = cell_table(rng, row, col, 8)                        # per-cell random values

    fine = noise_fields(rng, S, 2, slope=1.0, fmin=8.0)
    if bricks:
        chip_n = noise_fields(rng, S, 1, slope=2.0, fmin=2.0, fmax=width / 1.5)[0]
        chip = np.maximum(chip_n - 0.5, 0) ** 1.5 * rng.uniform(0.2, 0.6)
        d_eff = d - chip * joint * 1.5
    else:
        d_eff = d
    grout = 1.0 - smoothstep(joint - 0.6 * pitch, joint + 0.6 * pitch, d_eff)
    face = smoothstep(joint, joint + bevel, d_eff)

    # height: cell faces with a per-cell tilt, recessed grout with sandy noise
    tilt = (cell[..., 0] - 0.5) * (fu - 0.5) * cell_w + (cell[..., 1] - 0.5) * (fv - 0.5) * cell_h
    tilt *= (0.04 if bricks else 0.01) * rng.uniform(0.2, 1.0)
    if bricks:
        surf = nz[3] * rng.uniform(0.02, 0.08) + fine[0] * rng.uniform(0.01, 0.03)
    else:
        surf = nz[3] * rng.uniform(0.0, 0.01) + fine[0] * rng.uniform(0.0, 0.002)
    sand = fine[1] * (0.03 if bricks else 0.01)
    height = face * (tilt + surf) + (1 - face) * (-depth) + grout * sand
    height = blur(height.astype(np.float32), 0.5)

    # albedo
    if bricks:
        palette = rng.choice(["red", "red", "brown", "buff", "grey"])
        hue, sat, val = {"red": ((0.0, 0.04), (0.45, 0.75), (0.35, 0.7)),
                         "brown": ((0.04, 0.09), (0.35, 0.65), (0.25, 0.55)),
                         "buff": ((0.08, 0.13), (0.3, 0.55), (0.55, 0.85)),
                         "grey": ((0.0, 1.0), (0.0, 0.08), (0.3, 0.7))}[palette]
        base = hsv(rng, hue, sat, val)
        var = vary(base, rng, 256, 0.3, 0.04)
        tile_col = var[(cell[..., 2] * 255).astype(np.int32)]           # [S, S, 3]
        burnt = np.clip(nz[4] * 0.5, 0, 1) * rng.uniform(0.0, 0.6)
        mottle = 1.0 + 0.15 * fine[0] - burnt
        grout_col = hsv(rng, (0.05, 0.12), (0.0, 0.15), (0.35, 0.8))
    else:
        palette = rng.choice(["plain", "plain", "checker", "mosaic"])
        base = hsv(rng, (0.0, 1.0), (0.0, rng.choice([0.15, 0.7])), (0.25, 0.95))
        other = hsv(rng, (0.0, 1.0), (0.0, 0.8), (0.1, 0.95))
        var = vary(base, rng, 256, rng.uniform(0.02, 0.15), 0.03)
        tile_col = var[(cell[..., 2] * 255).astype(np.int32)]
        if palette == "checker":
            alt = ((row + col) % 2 == 1)[..., None]
            tile_col = np.where(alt, vary(other, rng, 1, 0, 0)[0], tile_col)
        elif palette == "mosaic":
            pick = (cell[..., 3] < 0.4)[..., None]
            tile_col = np.where(pick, other * (0.85 + 0.3 * cell[..., 4:5]), tile_col)
        mottle = 1.0 + rng.uniform(0.0, 0.08) * nz[4]
        grout_col = hsv(rng, (0.05, 0.15), (0.0, 0.12), (0.15, 0.75))
    dirt = 1.0 + 0.25 * fine[1]
    tile_rgb = np.transpose(tile_col, (2, 0, 1)) * mottle[None]
    grout_rgb = chw(grout_col, dirt * (0.75 + 0.25 * smoothstep(0.0, joint, d_eff)))
    albedo = lerp(tile_rgb, grout_rgb, grout[None])

    # roughness and specular
    if bricks:
        r_face = rng.uniform(0.55, 0.8) + 0.08 * fine[0]
        r_grout = rng.uniform(0.85, 1.0)
        f_face, f_grout = dielectric_f0(rng, 0.03, 0.045), dielectric_f0(rng, 0.02, 0.035)
    else:
        glaze = rng.random() < 0.7
        r_face = (rng.uniform(0.1, 0.3) if glaze else rng.uniform(0.4, 0.65)) \
            + 0.03 * nz[4] + 0.1 * cell[..., 5] * (not glaze)
        r_grout = rng.uniform(0.8, 1.0)
        f_face, f_grout = dielectric_f0(rng, 0.04, 0.06), dielectric_f0(rng, 0.02, 0.035)
    rough = lerp(r_face, r_grout + 0.05 * fine[1], grout)
    spec = lerp(np.float32(f_face), np.float32(f_grout), grout)
    return Layers(albedo, height, rough, spec, width, rng.uniform(0.7, 1.3),
                  masks={"grout": grout.astype(np.float32)},
                  params={"variant": str(palette), "bond": str(bond)})


def _bricks(rng, S):
    return _tiles(rng, S, bricks=True)


def _wood(rng: np.random.Generator, S: int) -> Layers:
    width = rng.uniform(10.0, 45.0)
    pitch = width / S
    x, y = coords(S, width)                                    # grain along x (columns)
    plank_w = rng.uniform(6.0, 20.0)
    planks = rng.random() < 0.7
    gap = rng.uniform(0.05, 0.15) if planks else 0.0
    gap = max(gap, 0.8 * pitch) if planks else 0.0
    seg_len = rng.uniform(40.0, 150.0)
    j = np.floor(y / plank_w).astype(np.int32) if planks else np.zeros_like(y, np.int32)
    b = y - j.astype(np.float32) * np.float32(plank_w) if planks else y   # across, cm
    seg_off = rng.uniform(0, seg_len, 64).astype(np.float32)
    seg = np.floor((x + seg_off[j % 64]) / seg_len).astype(np.int32) if planks \
        else np.zeros_like(x, np.int32)
    per = cell_table(rng, np.broadcast_to(j, (S, S)), seg, 6)  # per plank segment

    warp = noise_fields(rng, S, 2, slope=2.0, fmin=1.0, streak_angle=0.0, streak_sigma=1.5)
    fibre = noise_fields(rng, S, 2, slope=0.6, fmin=4.0, streak_angle=0.0, streak_sigma=2.0)
    blot = noise_fields(rng, S, 1, slope=1.8, fmin=2.0)[0]
    density = rng.uniform(1.5, 6.0)                             # rings per cm
    core = rng.uniform(0.5, 8.0)                                # distance of the pith, cm
    tilt = rng.uniform(-0.08, 0.08)                             # cut angle -> cathedrals
    b0 = (per[..., 0] - 0.5) * 20.0
    r = np.sqrt((b - b0) ** 2 + (core + tilt * (x - per[..., 1] * 30.0)) ** 2)
    r = r * density * (0.8 + 0.4 * per[..., 2]) + warp[0] * rng.uniform(0.5, 3.0)
    q = r - np.floor(r)                                         # position in the ring
    late = q ** rng.uniform(1.5, 6.0)                           # dark latewood at ring end

    light = hsv(rng, (0.05, 0.11), (0.3, 0.65), (0.4, 0.9))
    dark = light * rng.uniform(0.35, 0.7) * np.array([1.0, 0.85, 0.7], np.float32)
    plank_tone = 1.0 + 0.25 * (per[..., 3] - 0.5)
    tone = plank_tone * (1.0 + 0.08 * fibre[0] + 0.08 * blot)
    albedo = lerp(light.reshape(3, 1, 1), dark.reshape(3, 1, 1), late[None]) * tone[None]

    pores = np.maximum(-fibre[1], 0.0) * rng.uniform(0.002, 0.008)
    height = -late * rng.uniform(0.002, 0.01) - pores
    gapm = np.zeros((S, S), np.float32)
    if planks:
        edge = np.minimum(b, plank_w - b)
        end = (x + seg_off[j % 64]) / seg_len
        end = np.minimum(end - np.floor(end), np.ceil(end) - end) * seg_len
        dd = np.minimum(edge, end)
        gapm = 1.0 - smoothstep(gap - 0.6 * pitch, gap + 0.6 * pitch, dd)
        height = height - (1.0 - smoothstep(gap, gap + 0.15, dd)) * 0.08
        albedo = albedo * (1.0 - 0.75 * gapm[None])
    height = height + (per[..., 4] - 0.5) * 0.01 * (b / plank_w) * planks

    varnish = rng.random() < 0.6
    if varnish:
        rough = rng.uniform(0.15, 0.35) + 0.01 * blot + 0.03 * late
    else:
        rough = rng.uniform(0.55, 0.8) + 0.1 * late + 0.05 * fibre[0]
    rough = lerp(rough, 0.9, gapm)
    spec = np.float32(dielectric_f0(rng, 0.035, 0.055))
    layers = Layers(albedo.astype(np.float32), height.astype(np.float32), rough,
                    np.broadcast_to(spec, (S, S)), width, rng.uniform(0.6, 1.5),
                    masks={"latewood": late.astype(np.float32), "gap": gapm.astype(np.float32)},
                    params={"variant": "varnished" if varnish else "raw", "planks": planks})
    if rng.random() < 0.5:                                      # grain along rows instead
        transpose(layers)
    return layers


def _stone(rng: np.random.Generator, S: int) -> Layers:
    variant = str(rng.choice(["marble", "granite", "rock", "cobbles"]))
    masks = {}
    if variant == "marble":
        width = rng.uniform(10.0, 40.0)
        n = noise_fields(rng, S, 4, slope=2.2, fmin=1.0)
        wiggle = noise_fields(rng, S, 1, slope=1.6, fmin=3.0)[0]
        if rng.random() < 0.5:                                    # banded: parallel veins
            x, y = coords(S, 1.0)
            ang = rng.uniform(0, math.pi)
            band = (x * math.cos(ang) + y * math.sin(ang)) * rng.uniform(1.0, 4.0)
            warped = np.sin(2 * np.pi * band + rng.uniform(0.5, 2.0) * n[0]) * 1.5 \
                + 0.15 * wiggle
        else:
            warped = n[0] + 0.15 * wiggle
        vein = np.exp(-(warped / rng.uniform(0.04, 0.15)) ** 2)
        fine = np.exp(-((n[2] + 0.2 * wiggle) / rng.uniform(0.02, 0.05)) ** 2) \
            * rng.uniform(0.2, 0.7)
        veins = np.clip(vein + fine, 0, 1)
        base = hsv(rng, (0.0, 1.0), (0.0, 0.2), rng.choice([(0.75, 0.95), (0.05, 0.2),
                                                             (0.4, 0.7)]))
        vcol = hsv(rng, (0.0, 1.0), (0.0, 0.35), (0.05, 0.95))
        cloud = 1.0 + 0.08 * n[3]
        albedo = lerp(chw(base, cloud), chw(vcol, np.ones((S, S), np.float32)), veins[None])
        height = n[3] * 0.0005 + veins * -0.0008
        polished = rng.random() < 0.75
        rough = (rng.uniform(0.08, 0.2) if polished else rng.uniform(0.4, 0.6)) + 0.04 * veins
        masks["vein"] = veins.astype(np.float32)
    elif variant == "granite":
        width = rng.uniform(5.0, 20.0)
        grain = rng.uniform(0.2, 0.6)                                # cm
        n = noise_fields(rng, S, 5, slope=0.6, fmin=width / grain / 3,
                         fmax=min(width / grain * 1.5, 0.4 * S))
        cols = [hsv(rng, (0.0, 1.0), (0.0, 0.12), (0.6, 0.92)),      # quartz / feldspar
                hsv(rng, (0.0, 0.08), (0.1, 0.5), (0.35, 0.85)),     # pink feldspar
                hsv(rng, (0.0, 1.0), (0.0, 0.1), (0.25, 0.5)),
                hsv(rng, (0.0, 1.0), (0.0, 0.1), (0.02, 0.08))]      # mica / hornblende
        weights = rng.uniform(0.0, 1.0, 4).astype(np.float32)
        phase = np.argmax(n[:4] + weights.reshape(4, 1, 1), axis=0)
        palette = np.stack(cols)                                  # [4, 3]
        albedo = np.transpose(palette[phase], (2, 0, 1)) * (1 + 0.1 * n[4])[None]
        polished = rng.random() < 0.6
        bump = noise_fields(rng, S, 1, slope=1.2, fmin=4.0)[0]
        mica = (phase == 3).astype(np.float32)
        height = bump * (0.0005 if polished else rng.uniform(0.01, 0.04)) - 0.0005 * mica
        rough = (rng.uniform(0.08, 0.25) if polished else rng.uniform(0.55, 0.85)) \
            + 0.05 * mica
    elif variant == "rock":
        width = rng.uniform(15.0, 60.0)
        n = noise_fields(rng, S, 4, slope=1.3, fmin=1.0)
        ridged = 1.0 - np.abs(n[0])
        h01 = 0.6 * ridged + 0.4 * (n[1] * 0.5 + 0.5)
        amp = rng.uniform(0.3, 1.5)
        height = h01 * amp + noise_fields(rng, S, 1, slope=0.8, fmin=16.0)[0] * 0.01
        cav = cavity(height, S / 32)
        a = hsv(rng, (0.02, 0.14), (0.05, 0.35), (0.2, 0.6))
        b = hsv(rng, (0.0, 1.0), (0.0, 0.15), (0.2, 0.7))
        mix = smoothstep(-0.8, 0.8, n[2])
        albedo = lerp(a.reshape(3, 1, 1), b.reshape(3, 1, 1), mix[None]) \
            * (1.0 + 0.5 * np.clip(cav, -0.7, 0.5))[None] * (1 + 0.1 * n[3])[None]
        rough = rng.uniform(0.7, 0.9) - 0.1 * np.clip(cav, -1, 1) + 0.04 * n[3]
        masks["cavity"] = np.clip(-cav, 0, 1).astype(np.float32)
    else:                                                         # cobbles / flagstones
        width = rng.uniform(25.0, 90.0)
        pitch = width / S
        k = int(rng.integers(3, 8))
        g = (np.stack(np.meshgrid(np.arange(k), np.arange(k)), -1).reshape(-1, 2) + 0.5
             + rng.uniform(-0.35, 0.35, (k * k, 2)))
        labels, dist = voronoi(S, g * (S / k))
        d_cm = dist * pitch
        per = label_values(rng, labels, 4)
        n = noise_fields(rng, S, 3, slope=1.4, fmin=3.0)
        joint = max(rng.uniform(0.3, 1.2), pitch)
        d_eff = d_cm + n[0] * 0.3 * joint
        gapm = 1.0 - smoothstep(joint - pitch, joint + pitch, d_eff)
        dome = rng.uniform(0.3, 2.0)
        r0 = width / k * rng.uniform(0.15, 0.4)
        height = (1 - np.exp(-np.maximum(d_eff - joint, 0) / r0)) * dome \
            + n[1] * 0.05 + per[..., 0] * 0.3
        base = hsv(rng, (0.02, 0.14), (0.0, 0.3), (0.25, 0.7))
        var = vary(base, rng, 256, 0.3, 0.12)
        sc = np.transpose(var[(per[..., 1] * 255).astype(np.int32)], (2, 0, 1))
        fill = hsv(rng, (0.05, 0.12), (0.05, 0.4), (0.1, 0.5))
        albedo = lerp(sc * (1 + 0.12 * n[2])[None], chw(fill, 1 + 0.2 * n[2]), gapm[None])
        rough = lerp(rng.uniform(0.55, 0.85) + 0.05 * n[2], 0.95, gapm)
        masks["grout"] = gapm.astype(np.float32)
    spec = np.broadcast_to(np.float32(dielectric_f0(rng, 0.03, 0.055)), (S, S))
    return Layers(albedo.astype(np.float32), height.astype(np.float32), rough, spec, width,
                  rng.uniform(0.7, 1.3), masks=masks, params={"variant": variant})


def _noise(rng: np.random.Generator, S: int) -> Layers:
    width = rng.uniform(5.0, 60.0)
    n = noise_fields(rng, S, 4, slope=rng.uniform(0.8, 2.2), fmin=rng.uniform(1.0, 6.0))
    corr = rng.uniform(-1, 1)
    t = smoothstep(-1.5, 1.5, corr * n[0] + (1 - abs(corr)) * n[1])
    k = int(rng.integers(2, 4))
    cols = np.stack([hsv(rng, (0, 1), (0, 0.8), (0.05, 0.9)) for _ in range(k)])
    pos = t * (k - 1)
    i0 = np.clip(np.floor(pos).astype(np.int32), 0, k - 2)
    w = (pos - np.floor(pos))[..., None]
    w = np.where((pos >= k - 1)[..., None], 1.0, w).astype(np.float32)
    albedo = np.transpose(cols[i0] * (1 - w) + cols[i0 + 1] * w, (2, 0, 1))
    height = n[0] * rng.uniform(0.0, 0.05) * width / 10
    rough = np.clip(rng.uniform(0.2, 0.8) + rng.uniform(-0.3, 0.3) * n[2]
                    + rng.uniform(-0.2, 0.2) * (t - 0.5), 0.1, 1.0)
    f0 = dielectric_f0(rng)
    spec = np.float32(f0) * (1.0 + 0.1 * np.clip(n[3], -2, 2))
    return Layers(albedo.astype(np.float32), height.astype(np.float32), rough,
                  np.clip(spec, 0.02, 0.06), width, rng.uniform(0.5, 1.5))


def _scratched_metal(rng: np.random.Generator, S: int) -> Layers:
    width = rng.uniform(4.0, 20.0)
    name, f0 = metal_f0(rng)
    n = noise_fields(rng, S, 3, slope=1.6, fmin=1.5)
    base_r = rng.uniform(0.12, 0.5)
    rough = base_r + rng.uniform(0.01, 0.05) * n[0]              # smudges
    direction = rng.uniform(0, math.pi) if rng.random() < 0.6 else None
    count = int(rng.integers(40, 400))
    scratch = scratch_mask(rng, S, count, direction, rng.uniform(0.05, 0.4),
                           rng.uniform(0.2, 0.9))
    # a second, fainter population of short fine scratches
    scratch = np.maximum(scratch, 0.5 * scratch_mask(rng, S, count * 2, None, 0, 0.15))
    scratch = blur(scratch, 0.4)
    rough = rough + scratch * rng.uniform(0.1, 0.35)
    height = -scratch * rng.uniform(0.002, 0.006) + n[1] * 0.0005
    tarnish = np.zeros((S, S), np.float32)
    if rng.random() < 0.35:
        tarnish = smoothstep(0.3, 1.5, n[2]) * rng.uniform(0.4, 1.0)
    diffuse_col = hsv(rng, (0.03, 0.12), (0.2, 0.6), (0.02, 0.2))
    grime = np.clip(1.0 + 0.3 * n[0] + 1.5 * scratch, 0.2, 3.0)   # dirt in the scratches
    albedo = chw(np.float32(0.01) * f0, grime * (1.0 - tarnish)) + chw(diffuse_col, tarnish)
    spec = chw(f0, 1.0 - 0.55 * tarnish - 0.1 * scratch)
    rough = lerp(rough, rough + 0.3, tarnish)
    return Layers(albedo, height.astype(np.float32), rough, spec, width, rng.uniform(0.7, 1.3),
                  masks={"scratch": scratch, "tarnish": tarnish.astype(np.float32)},
                  params={"metal": name,
                          "direction": None if direction is None else float(direction)})


def _brushed_metal(rng: np.random.Generator, S: int) -> Layers:
    width = rng.uniform(4.0, 20.0)
    name, f0 = metal_f0(rng)
    direction = float(rng.uniform(0, math.pi))                   # image coords (col, row)
    streaks = noise_fields(rng, S, 3, slope=0.7, fmin=4.0, streak_angle=direction,
                           streak_sigma=rng.uniform(0.5, 2.0))
    smudge = noise_fields(rng, S, 1, slope=1.8, fmin=1.5)[0]
    height = streaks[0] * rng.uniform(0.0003, 0.0015) + streaks[1] * 0.0004
    rough = rng.uniform(0.2, 0.55) + rng.uniform(0.03, 0.08) * streaks[2] \
        + 0.03 * smudge
    spec = chw(f0, 1.0 + 0.03 * streaks[2])
    albedo = chw(np.float32(0.012) * f0, np.clip(1.0 + 0.3 * streaks[2] + 0.2 * smudge, 0.3, 2))
    return Layers(albedo, height.astype(np.float32), rough, spec, width, rng.uniform(0.7, 1.3),
                  params={"metal": name, "direction": direction})


def _fabric(rng: np.random.Generator, S: int) -> Layers:
    width = rng.uniform(2.0, 10.0)
    threads = int(rng.integers(12, max(13, min(56, S // 6))))
    pitch_t = width / threads                                    # cm per thread
    weave = str(rng.choice(["plain", "plain", "twill3", "twill4", "satin5", "basket"]))
    x, y = coords(S, 1.0)
    u, v = x * threads, y * threads                              # thread coordinates
    j, i = np.floor(u).astype(np.int32), np.floor(v).astype(np.int32)
    fu, fv = u - np.floor(u), v - np.floor(v)
    if weave == "plain":
        top = (i + j) % 2 == 0
    elif weave == "twill3":
        top = (i + j) % 3 == 0
    elif weave == "twill4":
        top = (i + j) % 4 < 2
    elif weave == "satin5":
        top = (2 * i + j) % 5 == 0
    else:
        top = ((i // 2) + (j // 2)) % 2 == 0
    top = np.broadcast_to(top, (S, S))
    tw = rng.uniform(0.7, 0.95)                                  # thread width / pitch
    prof_warp = np.sqrt(np.clip(1 - ((fu - 0.5) * 2 / tw) ** 2, 0, 1))   # across the warp
    prof_weft = np.sqrt(np.clip(1 - ((fv - 0.5) * 2 / tw) ** 2, 0, 1))
    sgn = np.where(top, np.float32(1.0), np.float32(-1.0))
    h_warp = prof_warp * (0.5 + 0.4 * sgn * np.sin(np.pi * fv))
    h_weft = prof_weft * (0.5 - 0.4 * sgn * np.sin(np.pi * fu))
    warp_vis = h_warp >= h_weft
    f_warp = noise_fields(rng, S, 1, slope=0.5, fmin=8.0, streak_angle=math.pi / 2,
                          streak_sigma=threads / 4)[0]
    f_weft = noise_fields(rng, S, 1, slope=0.5, fmin=8.0, streak_angle=0.0,
                          streak_sigma=threads / 4)[0]
    fibre = np.where(warp_vis, f_warp, f_weft)
    h = np.maximum(h_warp, h_weft) + 0.05 * fibre
    height = blur(h.astype(np.float32), 0.5) * pitch_t * 0.5

    c1 = hsv(rng, (0, 1), (0.0, 0.85), (0.1, 0.9))
    c2 = c1 if rng.random() < 0.5 else hsv(rng, (0, 1), (0.0, 0.85), (0.1, 0.9))
    if rng.random() < 0.3:                                       # yarn-dyed stripes / plaid
        k = int(rng.integers(2, 9))
        stripe = np.stack([hsv(rng, (0, 1), (0.2, 0.9), (0.05, 0.9)) for _ in range(3)])
        seq = rng.integers(0, 3, k)
        warp_c = stripe[seq[j % k]][0]                           # [S, 3]
        weft_c = stripe[seq[i % k]][:, 0] if rng.random() < 0.6 else np.broadcast_to(c2, (S, 3))
        warp_c = np.broadcast_to(warp_c[None], (S, S, 3))
        weft_c = np.broadcast_to(np.asarray(weft_c)[:, None], (S, S, 3))
        col = np.where(warp_vis[..., None], warp_c, weft_c)
        variant = weave + "+stripes"
    else:
        col = np.where(warp_vis[..., None], c1, c2)
        variant = weave
    shade = 0.55 + 0.45 * np.clip(np.maximum(h_warp, h_weft), 0, 1)  # baked occlusion
    albedo = np.transpose(col, (2, 0, 1)) * (shade * (1 + 0.12 * fibre))[None]
    rough = rng.uniform(0.7, 0.95) + 0.1 * (1 - shade) + 0.03 * fibre
    spec = np.broadcast_to(np.float32(dielectric_f0(rng, 0.025, 0.045)), (S, S))
    return Layers(albedo.astype(np.float32), height, rough, spec, width, rng.uniform(0.6, 1.2),
                  params={"variant": variant, "threads": threads})


def _leather(rng: np.random.Generator, S: int) -> Layers:
    width = rng.uniform(4.0, 20.0)
    pitch = width / S
    cell_cm = max(rng.uniform(0.08, 0.35), 4.0 * pitch)
    count = int(min((width / cell_cm) ** 2, 6000))
    labels, dist = voronoi(S, rng.uniform(0, S, (count, 2)))
    per = label_values(rng, labels, 2)
    d_cm = dist * pitch
    pebble = 1.0 - np.exp(-d_cm / (cell_cm * rng.uniform(0.15, 0.35)))
    n = noise_fields(rng, S, 3, slope=1.5, fmin=2.0)
    crease = np.exp(-(n[0] / rng.uniform(0.03, 0.1)) ** 2) * rng.uniform(0.0, 1.0)
    h01 = np.clip(pebble * (0.85 + 0.3 * per[..., 0]) - crease, -1, 1.3)
    amp = cell_cm * rng.uniform(0.06, 0.2)
    height = blur((h01 * amp + n[1] * amp * 0.3).astype(np.float32), 0.8)
    palette = str(rng.choice(["brown", "brown", "brown", "tan", "tan", "black", "dyed"]))
    hue, sat, val = {"brown": ((0.03, 0.09), (0.45, 0.8), (0.15, 0.45)),
                     "tan": ((0.07, 0.11), (0.35, 0.65), (0.5, 0.8)),
                     "black": ((0.0, 1.0), (0.0, 0.15), (0.04, 0.12)),
                     "dyed": ((0.0, 1.0), (0.4, 0.85), (0.2, 0.7))}[palette]
    base = hsv(rng, hue, sat, val)
    valley = 1.0 - np.clip(h01, 0, 1)
    albedo = chw(base, (1.0 - 0.45 * valley) * (1 + 0.1 * n[2]))
    rough = rng.uniform(0.35, 0.65) + 0.15 * valley + 0.03 * n[2]
    spec = np.broadcast_to(np.float32(dielectric_f0(rng, 0.035, 0.05)), (S, S))
    return Layers(albedo.astype(np.float32), height, rough, spec, width, rng.uniform(0.7, 1.3),
                  masks={"valley": valley.astype(np.float32)}, params={"variant": palette})


def _plaster(rng: np.random.Generator, S: int) -> Layers:
    width = rng.uniform(8.0, 40.0)
    pitch = width / S
    variant = str(rng.choice(["stucco", "skim", "venetian"]))
    n = noise_fields(rng, S, 4, slope=1.5, fmin=2.0)
    base = hsv(rng, (0.05, 0.16), (0.0, 0.25), (0.6, 0.95)) if rng.random() < 0.8 else \
        hsv(rng, (0.0, 1.0), (0.1, 0.35), (0.45, 0.9))
    if variant == "stucco":
        grit = noise_fields(rng, S, 1, slope=1.0, fmin=10.0)[0]
        ridged = 1.0 - np.abs(n[0])
        height = (ridged ** 2 * rng.uniform(0.05, 0.3) + grit * rng.uniform(0.01, 0.04))
        cav = cavity(height, S / 40)
        albedo = chw(base, (1.0 + 0.25 * np.clip(cav, -1, 0.5)) * (1 + 0.04 * n[1]))
        rough = rng.uniform(0.8, 0.95) + 0.05 * n[2]
    elif variant == "skim":
        levels = rng.uniform(1.5, 4.0)
        terr = np.floor(n[0] * levels) / levels                  # trowel overlaps
        terr = blur(terr.astype(np.float32), max(1.0, 0.1 / pitch))
        height = terr * rng.uniform(0.02, 0.08) + n[1] * 0.02
        albedo = chw(base, 1 + 0.05 * n[2])
        rough = rng.uniform(0.6, 0.9) + 0.05 * n[3]
    else:
        height = n[0] * 0.01 + n[1] * 0.005
        mott = smoothstep(-1.5, 1.5, n[2] + 0.5 * n[3])
        tone = base * rng.uniform(0.5, 0.9) * (1 + 0.1 * rng.uniform(-1, 1, 3)).astype(np.float32)
        albedo = lerp(base.reshape(3, 1, 1), tone.reshape(3, 1, 1),
                      mott[None] * rng.uniform(0.3, 1.0))
        rough = rng.uniform(0.2, 0.45) + 0.25 * smoothstep(-1, 1.5, n[3])
    # pores and small pits
    pits = np.zeros((S, S), np.uint8)
    for _ in range(int(rng.integers(0, 30))):
        c = (int(rng.uniform(0, S)), int(rng.uniform(0, S)))
        cv2.circle(pits, c, int(max(1, rng.uniform(0.02, 0.12) / pitch)), 255, -1, cv2.LINE_AA)
    pitm = blur(pits.astype(np.float32) / 255.0, 0.5)
    height = height - pitm * 0.05
    albedo = albedo * (1.0 - 0.4 * pitm[None])
    rough = rough + 0.1 * pitm
    spec = np.broadcast_to(np.float32(dielectric_f0(rng, 0.02, 0.04)), (S, S))
    return Layers(albedo.astype(np.float32), height.astype(np.float32), rough, spec, width,
                  rng.uniform(0.6, 1.2), masks={"pits": pitm}, params={"variant": variant})


def _paint(rng: np.random.Generator, S: int) -> Layers:
    width = rng.uniform(5.0, 40.0)
    paint_col = hsv(rng, (0, 1), (0.25, 0.9), (0.2, 0.9)) if rng.random() < 0.75 else \
        hsv(rng, (0, 1), (0.0, 0.08), (0.75, 0.95))
    finish = str(rng.choice(["gloss", "satin", "matte"]))
    r_paint = {"gloss": (0.1, 0.25), "satin": (0.3, 0.45), "matte": (0.55, 0.8)}[finish]
    direction = float(rng.uniform(0, math.pi))
    brush = noise_fields(rng, S, 1, slope=0.8, fmin=6.0, streak_angle=direction,
                         streak_sigma=rng.uniform(1.0, 4.0))[0]
    n = noise_fields(rng, S, 4, slope=1.5, fmin=2.0)
    paint_h = brush * rng.uniform(0.0005, 0.003)
    substrate = str(rng.choice(["metal", "rust", "wood", "concrete"]))
    chip = np.zeros((S, S), np.float32)
    if rng.random() < 0.75:
        thr = rng.uniform(0.4, 1.6)
        edge = n[0] + 0.35 * n[1]
        chip = smoothstep(thr - 0.03, thr + 0.03, edge)
        chip = blur(chip, 0.5)
    thick = rng.uniform(0.01, 0.04)
    height = (1 - chip) * (thick + paint_h) + chip * n[2] * 0.003
    height = blur(height.astype(np.float32), 0.5)
    albedo_p = chw(paint_col, 1 + 0.03 * n[3])
    rough_p = rng.uniform(*r_paint) + 0.03 * n[3]
    if substrate == "metal":
        _, f0 = metal_f0(rng)
        f0 = f0 * 0.8
        rust = smoothstep(0.0, 1.5, n[3]) * rng.uniform(0, 1)
        rust_col = hsv(rng, (0.02, 0.07), (0.5, 0.8), (0.15, 0.4))
        albedo_s = chw(np.float32(0.02) * f0, 1 - rust) + chw(rust_col, rust)
        spec_s = chw(f0, 1 - rust) + chw(np.full(3, 0.04, np.float32), rust)
        rough_s = lerp(rng.uniform(0.25, 0.5), 0.9, rust)
        metal = chip * (1 - rust)
    else:
        hue, sat, val = {"rust": ((0.02, 0.07), (0.5, 0.85), (0.1, 0.4)),
                         "wood": ((0.05, 0.1), (0.3, 0.6), (0.3, 0.7)),
                         "concrete": ((0.0, 1.0), (0.0, 0.1), (0.3, 0.6))}[substrate]
        albedo_s = chw(hsv(rng, hue, sat, val), 1 + 0.15 * n[2])
        spec_s = chw(np.full(3, dielectric_f0(rng, 0.02, 0.04), np.float32),
                     np.ones((S, S), np.float32))
        rough_s = rng.uniform(0.7, 0.95) + 0.05 * n[2]
        metal = np.zeros((S, S), np.float32)
    f_paint = np.full(3, dielectric_f0(rng, 0.04, 0.06), np.float32)
    albedo = lerp(albedo_p, albedo_s, chip[None])
    spec = lerp(chw(f_paint, np.ones((S, S), np.float32)), spec_s, chip[None])
    rough = lerp(rough_p, rough_s, chip)
    return Layers(albedo.astype(np.float32), height, rough, spec, width, rng.uniform(0.7, 1.3),
                  masks={"chip": chip.astype(np.float32), "metal": metal.astype(np.float32)},
                  params={"variant": finish, "substrate": substrate, "direction": direction})


BUILDERS = {
    "tiles": _tiles,
    "bricks": _bricks,
    "wood": _wood,
    "stone": _stone,
    "noise": _noise,
    "scratched_metal": _scratched_metal,
    "brushed_metal": _brushed_metal,
    "fabric": _fabric,
    "leather": _leather,
    "plaster": _plaster,
    "paint": _paint,
}
