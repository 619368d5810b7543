"""Vectorised parsing of decimal numbers in text (numpy only, no bpy): the OBJ reader's fast path.

numpy's own text parsers (``np.fromstring(sep=" ")``, ``float()`` per token, ``np.array(tokens,
float)``) all run at about 40 MB/s; these work on the bytes as arrays instead (about 5x faster):

* the text is cut after newlines into blocks of a few MiB, each copied once between padding (so
  every word read stays inside) and read on its own thread (numpy releases the GIL); a block's
  lines are found from its newlines, a line's lead byte ('v', 'f') is checked and made a space;
* the separators are found with one byte comparison and one ``flatnonzero``;
* each token's digit runs are read eight ASCII digits at a time as little-endian ``uint64`` words
  (an unaligned strided view of the bytes, gathered at each run's end, a run's words in one
  gather) and combined with the three-multiplication "SWAR" digit reduction; the first word's
  point is moved out by one shift, so one reduction reads the digits around it;
* a decimal ``M * 10**e`` becomes the float64 that ``float()`` gives (correct rounding): exactly
  by one IEEE operation when ``M <= 2**53`` and ``|e| <= 22`` (both exact as doubles: Clinger's
  fast path), otherwise by a double-double quotient or product (Dekker's exact products) whose error
  is below ``2**-100`` relative, accepted only when that approximation is farther than ``2**-37``
  ulp from a rounding boundary (a midpoint between two doubles); a block whose exponents all
  lie in -22..0 (full-precision files, as ``write_obj`` prints them) takes the quotient for every
  token (no subsets); the few tokens left (about
  none in real files: near-ties, more than 19 digits, exponents beyond the table, results
  near under/overflow) are parsed by ``float()`` itself.

Anything that is not a plain decimal number (``inf``, ``nan``, ``1_0``, ``0x1p3``, stray
characters) makes the functions return None: the caller then uses its slower readers, which also
word the errors, so results and messages stay exactly those of the per-line reader.

Arrays: the text is a ``(n,) uint8`` array; results are ``(k,)`` float64 / int64.
"""
from __future__ import annotations

import concurrent.futures
import os

import numpy as np

__all__ = ["parse_decimals", "parse_face_corners", "parse_together"]

_U = np.uint64
_H = _U(0x8080808080808080)
_ZEROS = _U(0x3030303030303030)
_M1, _K1 = _U(0x0F0F0F0F0F0F0F0F), _U(2561)
_M2, _K2 = _U(0x00FF00FF00FF00FF), _U(6553601)
_M3, _K3 = _U(0x0000FFFF0000FFFF), _U(42949672960001)
_S8, _S16, _S32 = _U(8), _U(16), _U(32)
# _KEEP[c]: the c high bytes of a word (the last c characters of an 8-byte window)
_KEEP = np.array([((1 << 64) - 1) << (8 * (8 - c)) & ((1 << 64) - 1) if c else 0
                  for c in range(9)], dtype=np.uint64)
# _KEEP_AT[i][L]: the bytes of window i (8 bytes, i-th back from a run's end) in a run of L digits
_KEEP_AT = [_KEEP[np.clip(np.arange(25) - 8 * i, 0, 8)] for i in range(3)]
_POW10_U = np.array([10 ** k for k in range(20)], dtype=np.uint64)
_PAD = 32                       # bytes of '0' before the text: every window starts inside

# 10**k as double-double (hi + lo, error < 2**-106 relative) for k = 0..300, and hi's Dekker halves
_KMAX = 300
_P_HI = np.array([float(10 ** k) for k in range(_KMAX + 1)])
_P_LO = np.array([float(10 ** k - int(float(10 ** k))) for k in range(_KMAX + 1)])
_SPLIT = 134217729.0            # 2**27 + 1
_c = _P_HI * _SPLIT
_P_HH = _c - (_c - _P_HI)
_P_HL = _P_HI - _P_HH
del _c
_TWO53 = float(2 ** 53)
_TINY, _HUGE = 2.0 ** -960, 2.0 ** 1000


# text bytes per block: about 100,000 numbers (full-precision coordinates) or 100,000 corners
# (a few MiB of temporaries a thread; larger blocks measured faster than 256 KiB ones here, with
# two threads: less Python between the array operations, which is what the threads wait on)
_CHUNK = 1 << 21
_FACE_CHUNK = 1 << 19


def _workers() -> int:
    """Threads for the blocks (numpy releases the GIL in the array operations): the CPUs this
    process may use, at most 4; 1 when there is a single CPU."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def _map(fn, jobs):
    """``[fn(job) for job in jobs]``, on a few threads when there are four blocks or more (each
    job writes its own slice of the result, so a job may run twice)."""
    jobs = list(jobs)
    workers = min(_workers(), len(jobs) // 2)
    if workers > 1:
        try:
            with concurrent.futures.ThreadPoolExecutor(workers) as pool:
                return list(pool.map(fn, jobs))
        except RuntimeError:     # no thread to be had (memory, limits): the blocks in turn
            pass
    return [fn(j) for j in jobs]


def _padded_block(buf, lo, hi):
    """A private copy of the whole lines ``buf[lo:hi]`` ((n,) uint8, ending in a newline) as
    ``(t, words, base)``: ``t`` (hi - lo + 1,) uint8 is a newline then those lines (writable);
    ``words`` (m,) the little-endian uint64 words at every byte offset of the copy (an unaligned
    strided view), ``words[base + i]`` the 8 bytes from ``t[i]``; _PAD bytes before ``t`` and 8
    after keep every window a step reads inside the copy."""
    m = hi - lo
    out = np.empty(m + _PAD + 8, np.uint8)
    out[:_PAD - 1] = 48
    out[_PAD - 1] = 10
    out[_PAD:_PAD + m] = buf[lo:hi]
    out[_PAD + m:] = 32
    # little-endian whatever the machine (the digit arithmetic reads the first byte lowest)
    words = np.ndarray(shape=(out.size - 7,), dtype="<u8", buffer=out, strides=(1,))
    return out[_PAD - 1:_PAD + m], words, _PAD - 1


def _blocks(buf, chunk):
    """``[(lo, hi), ...]``: ``buf`` ((n,) uint8 of whole lines, ending in a newline) cut after
    newlines into runs of about ``chunk`` bytes."""
    n = buf.size
    cuts = [0]
    for c in range(chunk, n, chunk):
        if c <= cuts[-1]:
            continue
        j = _newline_from(buf, c)
        if j < 0 or j + 1 >= n:
            break
        cuts.append(j + 1)
    cuts.append(n)
    return list(zip(cuts[:-1], cuts[1:]))


def _newline_from(buf, c):
    """Offset of the first newline at or after ``c`` in ``buf`` ((n,) uint8), -1 when none."""
    step = 4096
    while c < buf.size:
        hit = np.flatnonzero(buf[c:c + step] == 10)
        if hit.size:
            return c + int(hit[0])
        c += step
        step *= 4
    return -1


def _eight_digits(w):
    """(k,) uint64 values of words of 8 ASCII digits (first = most significant, lowest byte)."""
    w = w - _ZEROS
    w = ((w & _M1) * _K1) >> _S8
    w = ((w & _M2) * _K2) >> _S16
    return ((w & _M3) * _K3) >> _S32


def _runs(words, end, length, n_words):
    """(k,) uint64 values of the digit runs ending at ``end`` (exclusive, padded offsets) of
    ``length`` digits each (0..8*n_words; 0 gives 0; more than 19 wrap); windows of 8 read
    backwards from the end (the n_words words of a run in one gather)."""
    if n_words == 1:
        got = [words[end - 8]]
    else:
        buf = words.base                 # the bytes under the word view (words[p]: buf[p:p + 8])
        span = np.ndarray(shape=(buf.size - 8 * n_words + 1,), dtype=f"V{8 * n_words}",
                          buffer=buf, strides=(1,))
        g = span[end - 8 * n_words].view("<u8").reshape(-1, n_words)
        got = [g[:, n_words - 1 - i] for i in range(n_words)]
    value = None
    for i, w in enumerate(got):
        keep = _KEEP_AT[i][length]
        v = _eight_digits((w & keep) | (_ZEROS & ~keep))
        value = v if value is None else value + v * _POW10_U[8 * i]
    return value


def _windows(max_len):
    return max(1, -(-int(max_len) // 8))


_DOTS = _U(0x2E2E2E2E2E2E2E2E)
_SLASHES = _U(0x2F2F2F2F2F2F2F2F)
_LOW7 = _U(0x7F7F7F7F7F7F7F7F)
# _FIRST[c]: the c low bytes of a word (the first c characters from its address)
_FIRST = np.array([(1 << (8 * c)) - 1 for c in range(9)], dtype=np.uint64)


def _first_byte(words, at, length, pattern):
    """Index (0..7) of the first byte equal to ``pattern``'s in the words at ``at`` ((k,) padded
    offsets), among their first ``length`` ((k,) 0..8) bytes; 8 where there is none."""
    return _first_in_word(words[at], length, pattern)


def _first_in_word(w, length, pattern):
    """_first_byte of the (k,) uint64 words ``w`` themselves."""
    t = w ^ pattern
    nonzero = (((t & _LOW7) + _LOW7) | t) & _H       # high bit of each byte != 0 (exact)
    hit = ~nonzero & _H & _FIRST[length]
    low = hit & (~hit + _U(1))                       # lowest set bit (0 when none)
    # its bit index from the float exponent (exact: a power of two), byte = (bit - 7) / 8
    bit = (low.astype(np.float64).view(np.uint64) >> _U(52)).view(np.int64) - 1023
    return np.where(hit == 0, 8, (bit - 7) >> 3)


# ----------------------------------------------------------------------------- face corners

def parse_face_corners(fa, lead: int = 102):
    """The corners of OBJ face lines: ``fa`` (n,) uint8 holds whole lines, each the byte
    ``lead`` ('f'), a space, corners separated by single spaces, and a newline.  A corner is
    ``a``, ``a/b``, ``a//c`` or ``a/b/c`` with the same number of slashes in every corner of a
    block; only ``a`` is read.  Returns ``(counts (P,) int64, a (L,) int64 as written)``, or None
    for anything else (negative indices, tabs, double or trailing spaces, empty lines, other
    characters, > 8 digits): the caller then uses its general reader.  ``fa`` is not written to."""
    return parse_together(corners=(fa, lead))[1]


def _corners_block(t, words, base, lead):
    """parse_face_corners of one block ``t`` (a newline, then whole lines; see _padded_block;
    its lead bytes are made spaces)."""
    if t[-1] != 10:
        return None
    is_lead = t == lead
    n_lead = np.count_nonzero(is_lead)
    np.subtract(t, is_lead.view(np.uint8) * np.uint8(lead - 32), out=t)      # leads: spaces
    if np.count_nonzero(t > 57):                     # nothing else above '9'
        return None
    pos = np.flatnonzero(t <= 32)
    sep = t[pos]
    nlp = np.flatnonzero(sep == 10)                 # the newlines among the separators (t[0] first)
    n_lines = nlp.size - 1
    if np.count_nonzero(sep < 32) != nlp.size or n_lead != n_lines:
        return None                                  # only '\n' below ' '; a lead a line
    first = pos[nlp[:-1]] + 1                        # each line's first byte: its lead, then ' '
    if not is_lead[first].all() or (t[first + 1] != 32).any():
        return None
    gap = np.diff(pos)
    # adjacent separators only where a line starts: '\n', the lead made a space, its space
    if np.count_nonzero(gap == 1) != 2 * n_lines:
        return None
    counts = np.diff(nlp) - 2                        # c corners: 2 leading + (c - 1) + newline
    tok = np.flatnonzero(gap > 1)
    s = pos[tok] + 1
    length = pos[tok + 1] - s
    w = words[s + base]                              # each corner's first 8 bytes
    other = np.count_nonzero(t < 48) - pos.size      # bytes in '!'..'/': only '/' (a/b, a//c)
    if other:
        if np.count_nonzero(t == 47) != other:       # '-' (a relative index), '+', ',' ...
            return None
        j = _first_in_word(w, np.minimum(length, 8), _SLASHES)
        head = np.where(j < 8, j, length)            # the vertex index ends at the first '/'
    else:
        head = length
    if head.size and (head.min() < 1 or head.max() > 8):   # > 8 digits: beyond MAX_TEXT_BYTES
        return None
    return counts, _left_digits(w, head).view(np.int64)


# _SHL[c]: the shift moving a word's first c bytes to its top; _FILL[c]: '0' in the rest
_SHL = np.array([64 - 8 * c for c in range(9)], dtype=np.uint64)
_FILL = _ZEROS & ~_KEEP


def _left_digits(w, c):
    """(k,) uint64 values of the first ``c`` ((k,) 0..8) bytes of the words ``w``: digits."""
    return _eight_digits((w << _SHL[c]) | _FILL[c])


# ----------------------------------------------------------------------------- decimals

def parse_decimals(buf, per_line: int = 3, lead: int | None = None):
    """Decimal numbers (``[+-]digits[.digits][(e|E)[+-]digits]``, one of the two digit runs may
    be empty) of the text ``buf`` ((n,) uint8, whole lines each ending in a newline, numbers
    whitespace separated), as float64 identical to ``float()`` of each token.

    Every line must hold exactly ``per_line`` numbers, after the byte ``lead`` (such as 'v') as
    the line's first token where it is given.  ``buf`` is not written to.  Returns the
    (per_line * lines,) float64 array, or None when a token is not such a number or a line has
    another layout (the caller's slow path decides).
    """
    return parse_together(decimals=(buf, per_line, lead))[0]


def parse_together(decimals=None, corners=None, also=None):
    """``(parse_decimals(*decimals), parse_face_corners(*corners), also())``, each None where
    not asked for, with the blocks of both texts and the call ``also`` (a hash, say: something
    that releases the GIL) shared among the same threads, so that none waits for another's
    last block."""
    jobs = []
    if also is not None:
        jobs.append((2, None, None))
    texts = [None, None]
    for kind, spec, chunk in ((0, decimals, _CHUNK), (1, corners, _FACE_CHUNK)):
        if spec is None:
            continue
        buf = spec[0]
        if buf.size and buf[-1] != 10:
            texts[kind] = False
            continue
        texts[kind] = spec
        jobs += [(kind, buf, lohi) for lohi in _blocks(buf, chunk)]

    def run(job):
        kind, buf, lohi = job
        if kind == 2:
            return also()
        if kind == 0:
            return _decimals_block(*_padded_block(buf, *lohi), decimals[1], decimals[2])
        return _corners_block(*_padded_block(buf, *lohi), corners[1])
    got = _map(run, jobs)
    out = [None, None, got[0] if also is not None else None]
    for kind in (0, 1):
        if not texts[kind]:
            continue
        parts = [g for (j, g) in zip(jobs, got) if j[0] == kind]
        if any(p is None for p in parts):
            continue
        if kind == 0:
            out[0] = np.concatenate(parts) if parts else np.zeros(0, np.float64)
        elif parts:
            out[1] = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        else:
            out[1] = np.zeros(0, np.int64), np.zeros(0, np.int64)
    return tuple(out)


def _decimals_block(t, words, base, per_line, lead):
    """parse_decimals of one block ``t`` (a newline, then whole lines; see _padded_block)."""
    got = _number_tokens(t, per_line, lead)
    if got is None:
        return None
    s, e, n_low = got
    c0 = t[s]
    neg = c0 == 45
    signed = neg | (c0 == 43)
    mant0 = s + signed                                 # first mantissa byte
    got = _exponents(t, words, base, s, e)
    if got is None:
        return None
    mant_end, exp_val, n_esign = got
    mlen = mant_end - mant0
    w0, dot, todo, n_dot = _points(words, base + mant0, mant0, mant_end, mlen)
    # every byte below '0' is a separator, a sign at a token's start or after its 'e', or the
    # point found above: none other (a second point, a stray sign, '/', ',' ...)
    if np.count_nonzero(t < 48) != n_low + int(np.count_nonzero(signed)) + n_esign + n_dot:
        return None
    int_len = dot - mant0
    frac_len = mant_end - np.minimum(dot + 1, mant_end)
    if (int_len + frac_len < 1).any():
        return None
    slow = None
    if todo.size:                                      # a mantissa of more than 24 bytes
        slow = np.zeros(s.size, bool)
        slow[todo] = True
    if mlen.max() <= 8:                                # every mantissa in its first word
        M = _short_mantissas(w0, int_len, frac_len)
        e10 = -frac_len
    else:
        M, e10, slow = _long_mantissas(words, base, w0, dot, mant_end, int_len, frac_len, slow)
    if exp_val is not None:
        e10 = e10 + exp_val
    x, ok = _to_float(M, e10)
    if slow is not None:
        ok &= ~slow
    return _signed_or_parsed(x, ok, neg, t, s, e)


def _number_tokens(t, per_line, lead):
    """``(s, e, n_low)`` of a block ``t`` (a newline, then whole lines): the (k,) first and end
    (exclusive) offsets of its number tokens, ``per_line`` a line after the lead byte (then
    made a space in ``t``), and how many bytes of ``t`` are separators (below '!'), or None for
    another layout or control bytes other than tab, newline, vertical tab, form feed, return."""
    if t[0] != 10 or t[-1] != 10:
        return None
    pos = np.flatnonzero(t <= 32)                    # separators
    sep = t[pos]
    nlp = np.flatnonzero(sep == 10)                  # t[0] and each line's newline, among them
    nl = pos[nlp]
    n_lines = nl.size - 1
    ctrl = np.count_nonzero(sep < 32)
    if ctrl != nl.size and ctrl != np.count_nonzero((sep - np.uint8(9)) < 5):
        return None
    gap = np.diff(pos)
    n_low = pos.size
    if lead is not None:                 # the lead: a line's first byte, alone, then ' ' or tab
        first = nl[:-1] + 1
        after = t[first + 1]
        if ((gap[nlp[:-1]] != 2).any() or (t[first] != lead).any()
                or ((after != 32) & (after != 9)).any()):
            return None
        gap[nlp[:-1]] = 0                # not a number token
        t[first] = 32
        n_low += n_lines
    tok = np.flatnonzero(gap > 1)
    s = pos[tok] + 1                                   # token starts
    e = pos[tok + 1]                                   # token ends (exclusive)
    if s.size != per_line * n_lines:
        return None
    # token p*i starts after newline i, token p*i + p - 1 ends before newline i + 1: with the
    # count, every line holds p tokens
    if (s[::per_line] <= nl[:-1]).any() or (e[per_line - 1::per_line] > nl[1:]).any():
        return None
    return s, e, n_low


def _exponents(t, words, base, s, e):
    """``(mant_end (k,), exp_val (k,) int64 or None (no exponent), n_esign)`` of the tokens
    ``s``/``e`` of ``t``: each mantissa's end (its 'e'/'E' or the token's end), the exponents'
    values and how many carry a sign; None for bytes above '9' other than one 'e'/'E' a token
    followed by 1 to 8 digits."""
    ep = np.flatnonzero(t > 57)
    if ep.size == 0:
        return e, None, 0
    ce = t[ep]
    if not ((ce == 101) | (ce == 69)).all():
        return None
    et = np.searchsorted(s, ep, side="right") - 1
    if (np.diff(et) == 0).any():
        return None
    mant_end = e.copy()
    mant_end[et] = ep
    es = t[ep + 1]
    eneg = es == 45
    esign = eneg | (es == 43)
    x0 = ep + 1 + esign
    xlen = e[et] - x0
    if xlen.min() < 1 or xlen.max() > 8:
        return None
    xv = _runs(words, e[et] + base, xlen, 1).view(np.int64)
    exp_val = np.zeros(s.size, np.int64)
    exp_val[et] = np.where(eneg, -xv, xv)
    return mant_end, exp_val, int(np.count_nonzero(esign))


_BYTE1, _DOT1 = _U(0xFF00), _U(0x2E00)


def _points(words, at, mant0, mant_end, mlen):
    """``(w0, dot, todo, n_dot)``: each mantissa's first 8 bytes (k,) uint64 (``at``: its
    offsets in ``words``), the offset of its decimal point (the first '.' among its first 24
    bytes; ``mant_end`` where none), the (j,) tokens of more than 24 bytes without one there
    (left to float()), and how many points were found.  A point as the second byte (one digit
    before it, as most coordinates are written) is taken from one byte test; the others are
    searched."""
    w0 = words[at]
    second = ((w0 & _BYTE1) == _DOT1) & (mlen >= 2)          # (the byte inside the mantissa)
    dot = mant0 + 1
    todo = np.zeros(0, np.int64)
    if not second.all():
        if 4 * int(np.count_nonzero(second)) < 3 * mant0.size:     # many others: all of them
            dot, todo = _search_points(words, at, mant0, mant_end, mlen, w0)
        else:
            rest = np.flatnonzero(~second)
            dot[rest], todo = _search_points(words, at[rest], mant0[rest], mant_end[rest],
                                             mlen[rest], w0[rest])
            todo = rest[todo]
    return w0, dot, todo, mant0.size - int(np.count_nonzero(dot == mant_end))


def _search_points(words, at, mant0, mant_end, mlen, w0):
    """``(dot, todo)`` of _points, by a search of the mantissas' first 24 bytes."""
    j = _first_in_word(w0, np.minimum(mlen, 8), _DOTS)
    found = j < 8
    dot = np.where(found, mant0 + j, mant_end)
    todo = np.flatnonzero(~found & (mlen > 8))
    for i in (1, 2):
        if todo.size == 0:
            break
        left = mlen[todo] - 8 * i
        j = _first_byte(words, at[todo] + 8 * i, np.minimum(left, 8), _DOTS)
        found = j < 8
        dot[todo[found]] = mant0[todo[found]] + 8 * i + j[found]
        todo = todo[~found & (left > 8)]
    return dot, todo


def _signed_or_parsed(x, ok, neg, t, s, e):
    """The (k,) float64 ``x`` with the sign bits of ``neg``, the tokens not ``ok`` parsed by
    ``float()`` from ``t[s:e]``."""
    x = (x.view(np.uint64) | (neg.view(np.uint8).astype(np.uint64) << _U(63))).view(np.float64)
    if not ok.all():
        text = t.tobytes()
        for i in np.flatnonzero(~ok).tolist():
            x[i] = float(text[s[i]:e[i]])
    return x


def _short_mantissas(w0, int_len, frac_len):
    """(k,) uint64 mantissas (digits without the point) of the first bytes of the words ``w0``:
    ``int_len`` digits, the point, ``frac_len`` digits, at most 8 digits in all (at most 7 with
    a point): the bytes after the point are moved down over it, one pass of digit arithmetic
    reads them all."""
    low = _FIRST[int_len]
    joined = (w0 & low) | ((w0 >> _S8) & ~low)
    return _left_digits(joined, int_len + frac_len)


def _long_mantissas(words, base, w0, dot, mant_end, int_len, frac_len, slow):
    """``(M (k,) uint64, e10 (k,) int64, slow (k,) bool or None)`` of mantissas of any length:
    the first word ``w0`` gives the integer digits and the first fraction digits when the point
    is among its first 8 bytes (else digit windows read back from the point), windows read back
    from the mantissa's end the rest; ``slow`` gains the tokens whose mantissa does not fit 19
    digits (left to float())."""
    k = dot.size
    max_int, max_frac = int(int_len.max()), int(frac_len.max())
    if max_int > 19 or max_frac > 24:                  # leave such tokens to float()
        long_ = (int_len > 19) | (frac_len > 24)
        slow = long_ if slow is None else slow | long_
        int_len = np.where(long_, 0, int_len)
        frac_len = np.where(long_, 0, frac_len)
        max_int, max_frac = min(max_int, 19), min(max_frac, 24)
    if max_int <= 7:       # w0: the integer digits, the point, the first fraction digits
        first = np.minimum(frac_len, 7 - int_len)
        head = _short_mantissas(w0, int_len, first)
        rest = frac_len - first
    else:
        head = _runs(words, dot + base, int_len, _windows(max_int))
        rest = frac_len
    max_rest = int(rest.max())
    if max_rest == 0:
        M = head
    else:
        tail = _runs(words, mant_end + base, rest, _windows(max_rest))
        wide = np.flatnonzero(int_len + frac_len > 19)     # digits a uint64 may not hold
        if wide.size:      # M = head * 10**rest + tail must fit in uint64: checked in float
            rw = rest[wide]
            est = head[wide].astype(np.float64) * _P_HI[rw] + tail[wide].astype(np.float64)
            over = wide[(est >= 9.9e18) | (rw > 19)]
            if over.size:
                if slow is None:
                    slow = np.zeros(k, bool)
                slow[over] = True
                head[over] = 0
                tail[over] = 0
        M = head * _POW10_U[np.minimum(rest, 19)] + tail
    return M, -frac_len, slow


_EXP = _U(0x7FF0000000000000)
_MANT = _U(0x000FFFFFFFFFFFFF)
_ULP = _U(52 << 52)


def _to_float(M, e10):
    """RN(M * 10**e10) of (k,) uint64 M (< 10**19) and int64 e10, as (x (k,) float64, ok (k,)
    bool): where ok is False x is not certified (the caller parses those tokens itself)."""
    Mf = M.astype(np.float64)
    if int(e10.max()) <= 0 and int(e10.min()) >= -22:
        # no exponent beyond the exact powers of ten (what writers produce): one path for all
        kk = -e10
        if float(Mf.max()) <= _TWO53:                    # Clinger: one exact division each
            return Mf / _P_HI[kk], np.ones(M.size, bool)
        hi, lo = _dd_quotient(M, Mf, kk)
        return hi, _certified(hi, lo) | (M == 0)
    return _to_float_general(M, Mf, e10)


def _dd_quotient(M, Mf, kk):
    """``(hi, lo)`` (k,) float64: M / 10**kk as a double-double (error below 2**-100 relative)
    of (k,) uint64 M (Mf: M rounded to float64) and int kk (0.._KMAX): the first quotient, its
    remainder exactly (Dekker's product of the quotient and 10**kk's high part), a correction."""
    ml = (M - Mf.astype(np.uint64)).view(np.int64).astype(np.float64)   # M = Mf + ml exactly
    ph, phh, phl = _P_HI[kk], _P_HH[kk], _P_HL[kk]
    q1 = Mf / ph
    c = q1 * _SPLIT
    qh = c - (c - q1)
    ql = q1 - qh
    p = q1 * ph
    pe = ((qh * phh - p) + qh * phl + ql * phh) + ql * phl           # q1 * ph = p + pe exactly
    r = ((Mf - p) - pe) + ml                                         # ~ M - q1 * ph
    if int(kk.max()) > 22:                                           # 10**kk not a double
        r -= q1 * _P_LO[kk]
    q2 = r / ph
    hi = q1 + q2
    return hi, q2 - (hi - q1)


def _dd_product(M, Mf, kk):
    """``(hi, lo)`` (k,) float64: M * 10**kk as a double-double of (k,) uint64 M (Mf: M as
    float64) and int kk (0..22: 10**kk exact): Dekker's product plus the low part's."""
    ml = (M - Mf.astype(np.uint64)).view(np.int64).astype(np.float64)
    ph, phh, phl = _P_HI[kk], _P_HH[kk], _P_HL[kk]
    c = Mf * _SPLIT
    mhh = c - (c - Mf)
    mhl = Mf - mhh
    p = Mf * ph
    pe = ((mhh * phh - p) + mhh * phl + mhl * phh) + mhl * phl
    t = pe + ml * ph
    hi = p + t
    return hi, t - (hi - p)


_HALF_SAFE = 0.5 - 2.0 ** -37           # |lo| below this many ulps of hi: hi is RN(hi + lo)
_QUARTER_SAFE = 0.25 - 2.0 ** -37


def _certified(hi, lo):
    """(k,) bool: ``hi`` (normal, >= 2**-960) is the double nearest ``hi + lo`` (a double-double
    within 2**-100 relative of a decimal) however that error falls: ``hi + lo`` is farther
    than 2**-37 ulps (more than the error) from the midpoints around hi (the one below is a
    quarter ulp away when hi is a power of two)."""
    bits = hi.view(np.uint64)
    ulp = ((bits & _EXP) - _ULP).view(np.float64)       # hi's ulp
    alo = np.abs(lo)
    good = alo < ulp * _HALF_SAFE
    pow2 = (bits & _MANT) == 0
    if pow2.any():
        good &= ~(pow2 & (lo < 0)) | (alo < ulp * _QUARTER_SAFE)
    return good


def _to_float_general(M, Mf, e10):
    """_to_float of any exponents: exact where Clinger's conditions hold, double-double
    quotients and products where certified, the rest not ok (left to float())."""
    k = M.size
    ae = np.abs(e10)
    easy = (Mf <= _TWO53) & (ae <= 22)
    n_easy = int(np.count_nonzero(easy))
    if n_easy:
        P = _P_HI[np.minimum(ae, 22)]
        x = np.where(e10 < 0, Mf / P, Mf * P)
        ok = easy
    else:
        x = np.empty(k, np.float64)
        ok = np.zeros(k, bool)
    if n_easy == k:
        return x, ok
    hard = ~easy
    for sel, step in ((hard & (e10 < 0) & (e10 >= -_KMAX), _dd_quotient),
                      (hard & (e10 >= 0) & (e10 <= 22), _dd_product)):
        idx = np.flatnonzero(sel)
        if not idx.size:
            continue
        hi, lo = step(M[idx], Mf[idx], ae[idx])
        x[idx] = hi
        ok[idx] = _certified(hi, lo) & (hi >= _TINY) & (hi < _HUGE)
    zero = M == 0
    if zero.any():
        x[zero] = 0.0
        ok[zero] = True
    return x, ok
