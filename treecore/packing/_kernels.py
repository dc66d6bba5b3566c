"""numba kernels of the texture packing (paper §6): disjoint alpha supports share an RGB slot.

A texture's support is the set of its texels with alpha > 0, held as a bit mask of
W = ceil(M * M / 64) uint64 words (bit x of word x // 64 is texel x, row-major).
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return int((x * np.uint64(0x0101010101010101)) >> np.uint64(56))


@nb.njit("void(u1[:, ::1], u8[:, ::1], i8[::1], i8, i8)", cache=True, nogil=True)
def _support_masks(alpha, out_masks, out_count, k0, k1):
    """Bit masks of alpha > 0 of textures k0:k1 (``treecore._threads.over_range`` over n).
    alpha : (n, M*M); out_masks : (n, W); out_count : (n,) popcounts."""
    mm = alpha.shape[1]
    n_words = out_masks.shape[1]
    for k in range(k0, k1):
        cnt = 0
        for w in range(n_words):
            out_masks[k, w] = np.uint64(0)
        for x in range(mm):
            if alpha[k, x] > 0:
                out_masks[k, x >> 6] |= np.uint64(1) << np.uint64(x & 63)
                cnt += 1
        out_count[k] = cnt


@nb.njit("i8(u8[:, ::1], i8[::1], i8[::1], i8, i8, i8, i4[::1], u8[:, ::1])", cache=True, nogil=True)
def _first_fit(masks, count, order, window, full_bits, max_per_slot, out_slot, slot_mask):
    """Greedy first fit: each texture (in ``order``) joins an open slot it does not intersect.

    The slots tried are ``window`` consecutive ones of the open list from a cursor that goes
    round it: it stays on the slot a texture joined, or moves past the slots tried. So every
    open slot keeps being offered, not only the newest (on the synthetic tree: 147,658 RGB
    slots in 1.0 s at its default window 2022, against 165,622 in 1.0 s when the newest 5056
    were tried).

    masks : (n, W) supports; count : (n,) their popcounts; order : (n,) visiting order
    window : how many open slots are tried per texture
    full_bits : texels per slot (M * M); a slot that cannot take the smallest texture left
        is closed
    max_per_slot : 0 for no limit; 2 is the paper's pairing
    out_slot : (n,) the slot of every texture; slot_mask : (n, W) scratch, the union per slot
        (kept in open-list order, so that the scan reads memory in sequence)
    Returns the number of slots used.
    """
    n = masks.shape[0]
    n_words = masks.shape[1]
    cap = max(n, 1)
    open_ids = np.empty(cap, np.int64)     # slot id at each open-list position
    open_fill = np.empty(cap, np.int64)    # texels taken, per open-list position
    open_members = np.empty(cap, np.int64)
    free_hist = np.zeros(full_bits + 1, np.int64)  # open slots per number of free texels
    n_open = 0
    n_slots = 0
    cursor = 0
    smallest = full_bits
    for r in range(n):
        smallest = min(smallest, count[r])
    for r in range(n):
        k = order[r]
        need = count[k]
        pos = -1
        tries = 0
        for f in range(need, full_bits + 1):  # no open slot has room for it: skip the scan
            if free_hist[f] > 0:
                tries = min(window, n_open)
                break
        start = cursor if cursor < n_open else 0
        for step in range(tries):
            q = start + step
            if q >= n_open:
                q -= n_open
            if open_fill[q] + need <= full_bits:
                ok = True
                for w in range(n_words):
                    if (slot_mask[q, w] & masks[k, w]) != np.uint64(0):
                        ok = False
                        break
                if ok:
                    pos = q
                    break
        if pos < 0:
            cursor = (start + tries) % max(n_open, 1)
            pos = n_open
            n_open += 1
            open_ids[pos] = n_slots
            open_fill[pos] = 0
            open_members[pos] = 0
            for w in range(n_words):
                slot_mask[pos, w] = np.uint64(0)
            n_slots += 1
        else:
            cursor = pos
            free_hist[full_bits - open_fill[pos]] -= 1
        for w in range(n_words):
            slot_mask[pos, w] |= masks[k, w]
        open_fill[pos] += need
        open_members[pos] += 1
        out_slot[k] = open_ids[pos]
        if open_fill[pos] + smallest > full_bits or (max_per_slot > 0 and open_members[pos] >= max_per_slot):
            # closed: the last open slot takes its place in the open list
            last = n_open - 1
            open_ids[pos] = open_ids[last]
            open_fill[pos] = open_fill[last]
            open_members[pos] = open_members[last]
            for w in range(n_words):
                slot_mask[pos, w] = slot_mask[last, w]
            n_open -= 1
        else:
            free_hist[full_bits - open_fill[pos]] += 1
    return n_slots


@nb.njit("void(u1[:, :, ::1], i8[::1], i4[::1], u1[:, :, ::1])", cache=True, nogil=True)
def _fill_rgb(flat, used, slot_of, out_rgb):
    """out_rgb[slot_of[k], x] = flat[used[k], x, :3] wherever that texel's alpha > 0.

    flat : (n, M*M, 4) all textures; used : (k,) the textures with texels; out_rgb : (n_rgb, M*M, 3).
    Serial: textures sharing a slot write disjoint texels, but a loop in order stays simple
    and memory-bound anyway.
    """
    mm = flat.shape[1]
    for k in range(used.shape[0]):
        src = used[k]
        dst = slot_of[k]
        for x in range(mm):
            if flat[src, x, 3] > 0:
                out_rgb[dst, x, 0] = flat[src, x, 0]
                out_rgb[dst, x, 1] = flat[src, x, 1]
                out_rgb[dst, x, 2] = flat[src, x, 2]


@nb.njit("void(u1[:, :, ::1], u1[:, ::1], i4[::1], i4[::1], u1[:, :, ::1])", cache=True)
def _unpack_rgba(rgb, alpha, rgb_slot, alpha_slot, out):
    """out[k] = RGBA of texture k from its slots (k with alpha_slot >= 0); out : (n, M*M, 4)."""
    mm = alpha.shape[1]
    for k in range(alpha_slot.shape[0]):
        a = alpha_slot[k]
        if a < 0:
            continue
        r = rgb_slot[k]
        for x in range(mm):
            v = alpha[a, x]
            if v > 0:
                out[k, x, 0] = rgb[r, x, 0]
                out[k, x, 1] = rgb[r, x, 1]
                out[k, x, 2] = rgb[r, x, 2]
                out[k, x, 3] = v
