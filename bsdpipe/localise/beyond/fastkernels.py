"""Numba kernels of the fast forward filter (:mod:`bsdpipe.localise.beyond.fastfilter`).

Every kernel works on a sparse posterior: the stored states (ascending ids) and their masses
(or Viterbi log weights), the moves as CSR by source state (``ptr``, ``to``, ``logw``,
``change``, ``sign``, ``length``), the per-state descriptor code and the observation's
likelihood per code. Scratch arrays of one entry per state are passed in and left as found
(zeros / -inf / False). The motion models' flags are compile-time constants in the
specialised kernels (``forward_kernel_for``, ``viterbi_kernel_for``): the branches fold away,
about 3x faster per move than the generic kernels, which take them at run time.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

#: pruning bands: one octave each (binary exponent below the heaviest state); the last band
#: holds every state 2^-511 and lighter
N_BANDS = 512

# motion parameter vector (float64, FastFilter._motion_params): [0] turn mode (0 none,
# 1 signed, 2 binary), [1] observed class, [2] log floor, [3] heading on, [4] observed change,
# [5] 1 / sigma, [6] floor, [7] odometry on, [8] observed distance, [9] 1 / sigma,
# [10] odometry window in sigmas (0: none), [11] odometry floor (added to the Gaussian)
#
# The Markov error-pair emission weights each move by the pair of codes it joins: ``pair``
# (F, P, P), one table per factor f of the code, indexed [(code of the source state >>
# pshift[f]) & pmask[f], (code of the destination state >> pshift[f]) & pmask[f]], the move's
# weight the product over the factors (F = 1, pshift 0, pmask K - 1: one (K, K) table over
# the whole code); without it the kernels take a (1, 1, 1) placeholder and the per-code
# likelihood alone.


@nb.njit(cache=True, inline="always")
def _move_logw(m, logw, change, sign, length, mode, osign, lfloor, hon, oh, ish, fh, odo, od,
               isd, wz, fo):
    """Log weight of move m under the motion models (-inf: impossible)."""
    lw = logw[m]
    if odo:  # first: a move outside the odometry window costs nothing more
        z = (length[m] - od) * isd
        if wz > 0.0 and (z < -wz or z >= wz):
            return -np.inf
        if fo > 0.0:
            lw += math.log(math.exp(-0.5 * z * z) + fo)
        else:
            lw -= 0.5 * z * z
    if mode != 0:
        s = sign[m]
        if mode == 1:
            bad = s != osign
        else:
            bad = (s != 0) != (osign != 0)
        if bad:
            lw += lfloor
    if hon:
        z = oh - change[m]  # wrapped into [-180, 180) as the dense filter does
        while z >= 180.0:
            z -= 360.0
        while z < -180.0:
            z += 360.0
        z *= ish
        g = -0.5 * z * z
        if fh > 0.0:
            lw += math.log(math.exp(g) + fh)
        else:
            lw += g
    return lw


@nb.njit(cache=True, inline="always")
def _move_range(ptr, length, s, odo, od, isd, wz):
    """Moves of state s to visit: all, or with an odometry window (moves of each state sorted
    by length) those from the first with length >= d - wz sigma (binary search) up to the
    last with length < d + wz sigma."""
    m0 = ptr[s]
    m1 = ptr[s + 1]
    if odo and wz > 0.0:
        lo = od - wz / isd
        hi = od + wz / isd
        a, b = m0, m1
        while a < b:
            c = (a + b) >> 1
            if length[c] < lo:
                a = c + 1
            else:
                b = c
        m0 = a
        b = m1
        while a < b:
            c = (a + b) >> 1
            if length[c] < hi:
                a = c + 1
            else:
                b = c
        m1 = a
    return m0, m1


@nb.njit(cache=True, inline="always")
def _unpack(mp):
    """Motion parameters as scalars (kept out of the arrays the kernels write)."""
    return (int(mp[0]), int(mp[1]), mp[2], mp[3] != 0.0, mp[4], mp[5], mp[6], mp[7] != 0.0,
            mp[8], mp[9], mp[10], mp[11])


@nb.njit(cache=True, inline="always")
def _forward_body(act, mass, ptr, to, logw, change, sign, length,
                  code_of_state, lik_of_state, lik_code,
                  mp, acc, seen, out_idx, out_mass, pair, pshift, pmask, mode, hon, odo,
                  pon):
    """Sum-product step over the stored states (``act`` ascending); with ``pon`` each move
    also weighted by the product over the factors f of ``pair[f, source's code bits of f,
    destination's code bits of f]`` (the bits ``(code >> pshift[f]) & pmask[f]``). A
    state's likelihood is ``lik_code[lik_of_state[state]]``.

    ``acc`` (S,) zeros and ``seen`` (S,) False on entry and on return. With many stored
    states the destinations are read back by one scan of ``acc`` (dense mode), else from the
    list of touched states, sorted. Returns (n_out, z); out_idx ascending."""
    S = acc.size
    dense = act.size * 64 > S
    _m, osign, lfloor, _h, oh, ish, fh, _o, od, isd, wz, fo = _unpack(mp)
    n_out = 0
    for i in range(act.size):
        a = mass[i]
        if a == 0.0:
            continue
        s = act[i]
        cs = code_of_state[s]
        m0, m1 = _move_range(ptr, length, s, odo, od, isd, wz)
        for m in range(m0, m1):
            lw = _move_logw(m, logw, change, sign, length, mode, osign, lfloor, hon, oh, ish,
                            fh, odo, od, isd, wz, fo)
            if lw == -np.inf:
                continue
            t = to[m]
            if pon:
                ct = code_of_state[t]
                w = 1.0
                for f in range(pshift.size):
                    w *= pair[f, (cs >> pshift[f]) & pmask[f], (ct >> pshift[f]) & pmask[f]]
                acc[t] += a * math.exp(lw) * w
            else:
                acc[t] += a * math.exp(lw)
            if not dense and not seen[t]:
                seen[t] = True
                out_idx[n_out] = t
                n_out += 1
    z = 0.0
    if dense:
        for t in range(S):
            v = acc[t]
            if v != 0.0:
                acc[t] = 0.0
                v *= lik_code[lik_of_state[t]]
                if v > 0.0:
                    out_idx[n_out] = t
                    out_mass[n_out] = v
                    z += v
                    n_out += 1
        return n_out, z
    out_idx[:n_out].sort()
    k = 0
    for j in range(n_out):
        t = out_idx[j]
        seen[t] = False
        v = acc[t] * lik_code[lik_of_state[t]]
        acc[t] = 0.0
        if v > 0.0:
            out_idx[k] = t
            out_mass[k] = v
            z += v
            k += 1
    return k, z


@nb.njit(cache=True)
def prune_kernel(idx, mass, n, eps, max_states):
    """Keep the states that the pruning rule keeps (in place, order kept); returns
    (n_kept, kept mass). Bands: one octave each, by binary exponent below the heaviest."""
    mx = 0.0
    z = 0.0
    for j in range(n):
        z += mass[j]
        if mass[j] > mx:
            mx = mass[j]
    if mx <= 0.0:
        return 0, 0.0
    emax = math.frexp(mx)[1]
    cutoff = N_BANDS  # bands >= cutoff are dropped
    band = np.empty(n, np.int32)
    hist = np.zeros(N_BANDS, np.float64)
    cnt = np.zeros(N_BANDS, np.int64)
    for j in range(n):
        m = mass[j]
        if m <= 0.0:
            band[j] = N_BANDS  # zero mass: always dropped
            continue
        b = emax - math.frexp(m)[1]
        if b >= N_BANDS:
            b = N_BANDS - 1
        band[j] = b
        hist[b] += m
        cnt[b] += 1
    if eps > 0.0:
        budget = eps * z
        acc = 0.0
        b = N_BANDS - 1
        while b > 0:
            if acc + hist[b] > budget:
                break
            acc += hist[b]
            cutoff = b
            b -= 1
    if max_states > 0:
        total = 0
        for b in range(min(cutoff, N_BANDS)):
            total += cnt[b]
            if total > max_states:
                cutoff = max(b, 1)  # keep at least the heaviest band
                break
    k = 0
    kept = 0.0
    for j in range(n):
        if band[j] < cutoff:
            idx[k] = idx[j]
            mass[k] = mass[j]
            kept += mass[j]
            k += 1
    return k, kept


@nb.njit(cache=True, inline="always")
def _viterbi_body(act, delta, ptr, to, logw, change, sign, length, move_id,
                  code_of_state, lik_of_state,
                  loglik_code, mp, acc, acc_bp, acc_mid, seen, out_idx, out_delta, out_bp, mode,
                  hon, odo):
    """Max-product step (``act`` ascending). ``acc`` (S,) -inf, ``seen`` False on entry and
    return. Ties go to the move built first (lowest ``move_id``, the dense filter's order).
    out_bp: the slot (index into act) of the best predecessor. Returns n_out (ascending)."""
    S = acc.size
    dense = act.size * 64 > S
    _m, osign, lfloor, _h, oh, ish, fh, _o, od, isd, wz, fo = _unpack(mp)
    n_out = 0
    for i in range(act.size):
        d = delta[i]
        s = act[i]
        m0, m1 = _move_range(ptr, length, s, odo, od, isd, wz)
        for m in range(m0, m1):
            lw = _move_logw(m, logw, change, sign, length, mode, osign, lfloor, hon, oh, ish,
                            fh, odo, od, isd, wz, fo)
            if lw == -np.inf:
                continue
            c = d + lw
            t = to[m]
            if c > acc[t] or (c == acc[t] and move_id[m] < acc_mid[t]):
                acc[t] = c
                acc_bp[t] = i
                acc_mid[t] = move_id[m]
            if not dense and not seen[t]:
                seen[t] = True
                out_idx[n_out] = t
                n_out += 1
    if dense:
        for t in range(S):
            if acc[t] > -np.inf:
                out_idx[n_out] = t
                n_out += 1
    else:
        out_idx[:n_out].sort()
    for j in range(n_out):
        t = out_idx[j]
        seen[t] = False
        out_delta[j] = acc[t] + loglik_code[lik_of_state[t]]
        out_bp[j] = acc_bp[t]
        acc[t] = -np.inf
        acc_mid[t] = 1 << 62
    return n_out


# The motion flags are compile-time constants in the specialised kernels (the branches fold
# away: ~3x faster per move); ``_generic`` takes them at run time.
@nb.njit(cache=True)
def forward_generic(act, mass, ptr, to, logw, change, sign, length,
                    code_of_state, lik_of_state, lik_code,
                     mp, acc, seen, out_idx, out_mass, pair, pshift, pmask):
    u = _unpack(mp)
    return _forward_body(act, mass, ptr, to, logw, change, sign, length,
                         code_of_state, lik_of_state,
                         lik_code, mp, acc, seen, out_idx, out_mass, pair, pshift, pmask, u[0],
                         u[3], u[7], pair.shape[1] > 1)


@nb.njit(cache=True)
def forward_none(act, mass, ptr, to, logw, change, sign, length,
                 code_of_state, lik_of_state, lik_code,
                 mp, acc, seen, out_idx, out_mass, pair, pshift, pmask):
    return _forward_body(act, mass, ptr, to, logw, change, sign, length,
                         code_of_state, lik_of_state,
                         lik_code, mp, acc, seen, out_idx, out_mass, pair, pshift, pmask,
                         0, False, False, False)


@nb.njit(cache=True)
def forward_signed(act, mass, ptr, to, logw, change, sign, length,
                   code_of_state, lik_of_state, lik_code,
                   mp, acc, seen, out_idx, out_mass, pair, pshift, pmask):
    return _forward_body(act, mass, ptr, to, logw, change, sign, length,
                         code_of_state, lik_of_state,
                         lik_code, mp, acc, seen, out_idx, out_mass, pair, pshift, pmask,
                         1, False, False, False)


@nb.njit(cache=True)
def forward_heading(act, mass, ptr, to, logw, change, sign, length,
                    code_of_state, lik_of_state, lik_code,
                    mp, acc, seen, out_idx, out_mass, pair, pshift, pmask):
    return _forward_body(act, mass, ptr, to, logw, change, sign, length,
                         code_of_state, lik_of_state,
                         lik_code, mp, acc, seen, out_idx, out_mass, pair, pshift, pmask,
                         0, True, False, False)


@nb.njit(cache=True)
def forward_heading_odo(act, mass, ptr, to, logw, change, sign, length,
                        code_of_state, lik_of_state, lik_code,
                        mp, acc, seen, out_idx, out_mass, pair, pshift, pmask):
    return _forward_body(act, mass, ptr, to, logw, change, sign, length,
                         code_of_state, lik_of_state,
                         lik_code, mp, acc, seen, out_idx, out_mass, pair, pshift, pmask,
                         0, True, True, False)


@nb.njit(cache=True)
def forward_heading_pair(act, mass, ptr, to, logw, change, sign, length,
                         code_of_state, lik_of_state, lik_code,
                         mp, acc, seen, out_idx, out_mass, pair, pshift, pmask):
    return _forward_body(act, mass, ptr, to, logw, change, sign, length,
                         code_of_state, lik_of_state,
                         lik_code, mp, acc, seen, out_idx, out_mass, pair, pshift, pmask,
                         0, True, False, True)


@nb.njit(cache=True)
def forward_heading_odo_pair(act, mass, ptr, to, logw, change, sign, length,
                             code_of_state, lik_of_state, lik_code,
                             mp, acc, seen, out_idx, out_mass, pair, pshift, pmask):
    return _forward_body(act, mass, ptr, to, logw, change, sign, length,
                         code_of_state, lik_of_state,
                         lik_code, mp, acc, seen, out_idx, out_mass, pair, pshift, pmask,
                         0, True, True, True)


@nb.njit(cache=True)
def viterbi_generic(act, delta, ptr, to, logw, change, sign, length, move_id,
                    code_of_state, lik_of_state,
                     loglik_code, mp, acc, acc_bp, acc_mid, seen, out_idx, out_delta, out_bp):
    u = _unpack(mp)
    return _viterbi_body(act, delta, ptr, to, logw, change, sign, length, move_id,
                         code_of_state, lik_of_state,
                         loglik_code, mp, acc, acc_bp, acc_mid, seen, out_idx,
                         out_delta, out_bp, u[0], u[3], u[7])


@nb.njit(cache=True)
def viterbi_heading(act, delta, ptr, to, logw, change, sign, length, move_id,
                    code_of_state, lik_of_state,
                     loglik_code, mp, acc, acc_bp, acc_mid, seen, out_idx, out_delta, out_bp):
    return _viterbi_body(act, delta, ptr, to, logw, change, sign, length, move_id,
                         code_of_state, lik_of_state,
                         loglik_code, mp, acc, acc_bp, acc_mid, seen, out_idx,
                         out_delta, out_bp, 0, True, False)


@nb.njit(cache=True)
def viterbi_heading_odo(act, delta, ptr, to, logw, change, sign, length, move_id,
                         code_of_state, lik_of_state,
                         loglik_code, mp, acc, acc_bp, acc_mid, seen, out_idx,
                         out_delta, out_bp):
    return _viterbi_body(act, delta, ptr, to, logw, change, sign, length, move_id,
                         code_of_state, lik_of_state,
                         loglik_code, mp, acc, acc_bp, acc_mid, seen, out_idx,
                         out_delta, out_bp, 0, True, True)


# (turn mode, heading on, odometry on, pair emission on) -> specialised kernels; others use
# the generic one
FORWARD = {(0, False, False, False): forward_none, (1, False, False, False): forward_signed,
           (0, True, False, False): forward_heading, (0, True, True, False): forward_heading_odo,
           (0, True, False, True): forward_heading_pair,
           (0, True, True, True): forward_heading_odo_pair}
VITERBI = {(0, True, False): viterbi_heading, (0, True, True): viterbi_heading_odo}


@nb.njit(cache=True, inline="always")
def _heaviest(ids, masses, n):
    """(id, mass) of the heaviest of the first n entries; ties go to the lowest id."""
    best = -1
    bm = -1.0
    for k in range(n):
        if masses[k] > bm or (masses[k] == bm and ids[k] < best):
            bm = masses[k]
            best = ids[k]
    return best, bm


@nb.njit(cache=True)
def best_kernel(idx, mass, loc_of_state, node_of_state, loc_xy, r2, slot, lbuf, lmass):
    """(best node, best location, mass within the radius): location masses over the stored
    states, the heaviest location (ties: lowest id), its heaviest node (ties: lowest id)."""
    nl = 0
    for j in range(idx.size):
        loc = loc_of_state[idx[j]]
        p = slot[loc]
        if p < 0:
            slot[loc] = nl
            lbuf[nl] = loc
            lmass[nl] = mass[j]
            nl += 1
        else:
            lmass[p] += mass[j]
    best, bm = _heaviest(lbuf, lmass, nl)
    for k in range(nl):
        slot[lbuf[k]] = -1
    if best < 0:
        return -1, -1, 0.0
    bx = loc_xy[best, 0]
    by = loc_xy[best, 1]
    near = bm
    if r2 > 0.0 and np.isfinite(bx) and np.isfinite(by):
        near = 0.0
        for k in range(nl):
            dx = loc_xy[lbuf[k], 0] - bx
            dy = loc_xy[lbuf[k], 1] - by
            if dx * dx + dy * dy <= r2:
                near += lmass[k]
    # heaviest node at the best location
    nodes = np.empty(16, np.int64)
    nmass = np.zeros(16, np.float64)
    nn = 0
    for j in range(idx.size):
        if loc_of_state[idx[j]] != best:
            continue
        v = node_of_state[idx[j]]
        f = -1
        for k in range(nn):
            if nodes[k] == v:
                f = k
                break
        if f < 0:
            if nn == nodes.size:
                nodes = np.concatenate((nodes, np.empty(nn, np.int64)))
                nmass = np.concatenate((nmass, np.zeros(nn, np.float64)))
            nodes[nn] = v
            nmass[nn] = mass[j]
            nn += 1
        else:
            nmass[f] += mass[j]
    bn, _ = _heaviest(nodes, nmass, nn)
    return bn, best, near


@nb.njit(cache=True)
def backtrack_kernel(flat_state, flat_bp, slot0, node_of_state):
    """Node ids of the path ending at global slot ``slot0`` (back pointers -1 = start)."""
    n = 0
    s = slot0
    while s >= 0:
        n += 1
        s = flat_bp[s]
    out = np.empty(n, np.int32)
    s = slot0
    k = n - 1
    while s >= 0:
        out[k] = node_of_state[flat_state[s]]
        s = flat_bp[s]
        k -= 1
    return out


@nb.njit(cache=True)
def argmax_kernel(idx, delta):
    """Slot of the largest delta; ties go to the lowest state id."""
    b = -1
    for j in range(idx.size):
        if b < 0 or delta[j] > delta[b] or (delta[j] == delta[b] and idx[j] < idx[b]):
            b = j
    return b


@nb.njit(cache=True)
def margin_kernel(idx, delta, b, loc_of_state):
    """delta[b] minus the best delta at another location (inf when none)."""
    lb = loc_of_state[idx[b]]
    other = -np.inf
    for j in range(idx.size):
        if loc_of_state[idx[j]] != lb and delta[j] > other:
            other = delta[j]
    if other == -np.inf:
        return np.inf
    return delta[b] - other



def forward_kernel_for(flags: tuple[int, bool, bool], pair: bool = False):
    """The sum-product kernel for (turn mode, heading on, odometry on) and the pair emission."""
    return FORWARD.get((*flags, bool(pair)), forward_generic)


def viterbi_kernel_for(flags: tuple[int, bool, bool]):
    """The max-product kernel for (turn mode, heading on, odometry on)."""
    return VITERBI.get(flags, viterbi_generic)
