"""numba kernels of the texture packing (paper §6): disjoint alpha supports share an RGB slot.

A texture's support is the set of its texels with alpha > 0, held as a bit mask of
W = ceil(M * M / 64) uint64 words (bit x of word x // 64 is texel x, row-major).
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return int((x * np.uint64(0x0101010101010101)) >> np.uint64(56))


@nb.njit("void(u1[:, ::1], u8[:, ::1], i8[::1])", cache=True, parallel=True)
def _support_masks(alpha, out_masks, out_count):
    """Bit masks of alpha > 0. alpha : (n, M*M); out_masks : (n, W); out_count : (n,) popcounts."""
    n, mm = alpha.shape
    n_words = out_masks.shape[1]
    for k in nb.prange(n):
        cnt = 0
        for w in range(n_words):
            out_masks[k, w] = np.uint64(0)
        for x in range(mm):
            if alpha[k, x] > 0:
                out_masks[k, x >> 6] |= np.uint64(1) << np.uint64(x & 63)
                cnt += 1
        out_count[k] = cnt


@nb.njit("i8(u8[:, ::1], i8[::1], i8[::1], i8, i8, i8, i4[::1], u8[:, ::1])", cache=True)
def _first_fit(masks, count, order, window, full_bits, max_per_slot, out_slot, slot_mask):
    """Greedy first fit: each texture (in ``order``) joins an open slot it does not intersect.

    masks : (n, W) supports; count : (n,) their popcounts; order : (n,) visiting order
    window : how many open slots are tried, most recently opened first
    full_bits : texels per slot (M * M); a slot that cannot take the smallest texture left
        is closed
    max_per_slot : 0 for no limit; 2 is the paper's pairing
    out_slot : (n,) the slot of every texture; slot_mask : (n, W) scratch, the union per slot
    Returns the number of slots used.
    """
    n = masks.shape[0]
    n_words = masks.shape[1]
    open_ids = np.empty(max(n, 1), np.int64)
    fill = np.zeros(max(n, 1), np.int64)
    members = np.zeros(max(n, 1), np.int64)
    n_open = 0
    n_slots = 0
    smallest = full_bits
    for r in range(n):
        smallest = min(smallest, count[r])
    for r in range(n):
        k = order[r]
        found = -1
        pos = -1
        q = n_open - 1
        tried = 0
        while q >= 0 and tried < window:
            s = open_ids[q]
            if fill[s] + count[k] <= full_bits:
                ok = True
                for w in range(n_words):
                    if (slot_mask[s, w] & masks[k, w]) != np.uint64(0):
                        ok = False
                        break
                if ok:
                    found = s
                    pos = q
                    break
            tried += 1
            q -= 1
        if found < 0:
            found = n_slots
            n_slots += 1
            for w in range(n_words):
                slot_mask[found, w] = np.uint64(0)
            open_ids[n_open] = found
            pos = n_open
            n_open += 1
        for w in range(n_words):
            slot_mask[found, w] |= masks[k, w]
        fill[found] += count[k]
        members[found] += 1
        out_slot[k] = found
        if fill[found] + smallest > full_bits or (max_per_slot > 0 and members[found] >= max_per_slot):  # closed: drop it from the open list
            for q in range(pos, n_open - 1):
                open_ids[q] = open_ids[q + 1]
            n_open -= 1
    return n_slots
