"""A vectorized reader of kapture's ``reconstruction/observations.txt``: the arrays kapture's own
reader gives (``kapture_io.read_observations(..., reader="kapture")``, tested equal on every sample
and synthetic map and on awkward files), from numpy passes over the file's bytes instead of a dict
of Python tuples (10 s for the 2.8 M observations of a paper-size map; under 1 s here).

``read(obs_file, keypoints_type, image_names)`` returns (point, image, keypoint) in kapture's order,
or None for a file outside the plain forms handled here: kapture's reader then reads it, or words
the error.

May import: io_utils.
"""

import codecs
import locale
import os
import re

import numpy as np

from ..io_utils import InputError


def unknown_image(obs_file, point_id, image_name):
    problem = f"point {point_id} is observed in image {image_name!r}, which is not in records_camera.txt"
    return InputError(obs_file, problem)


ASCII_SPACE = np.zeros(256, dtype=bool)
ASCII_SPACE[[9, 10, 11, 12, 13, 28, 29, 30, 31, 32]] = True
NON_ASCII_SPACE = re.compile(r"[^\S\x00-\x7f]")
MAX_DIGITS = 18  # every 18-digit integer fits in int64
COMMA, NEWLINE = ord(","), ord("\n")
# Lines are parsed 4 MB at a time, so that numpy's temporaries stay in the CPU caches and in
# memory malloc reuses: on the paper's machine, fresh pages cost as much as the parsing.
CHUNK_BYTES = 1 << 22


def read(obs_file, keypoints_type, image_names):
    """What _observations_kapture returns, by vector ops on the file's bytes: kapture's reader
    builds a dict of Python tuples, 10 s for the 2.8M observations of a paper map.

    kapture's grammar (csv.table_from_file, observations_from_file): the file is read in text
    mode (\\r\\n and \\r end lines too); lines starting with ``#`` or holding only whitespace are
    skipped; the others are split on ``,``, each field stripped, and read as ``point_id,
    keypoints_type, [image_name, keypoint_id]*`` with int() ids and an unpaired last field
    ignored. Returns None for a file outside the plain forms handled here (a bad line, an id
    like ``1_000`` or in non-ASCII digits, non-ASCII whitespace, a NUL, not UTF-8): kapture's
    reader then reads it, or words the error."""
    names = [n.encode("utf-8") for n in image_names]
    table = _name_table(names)
    if table is None or any(b"\0" in n for n in names):
        return None  # names are compared as zero-padded bytes
    # read between zero paddings, so that _windows may read before the first or after the last field
    pad = max(MAX_DIGITS, table[0].shape[1] * 8)
    try:
        with open(obs_file, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            data = bytearray(pad + size + 1 + pad)
            size = f.readinto(memoryview(data)[pad : pad + size])
    except OSError:
        return None  # kapture's reader fails on it too, and says why
    if data.find(b"\r", pad, pad + size) >= 0:  # open() in text mode reads \r\n and \r as \n
        text = bytes(data[pad : pad + size]).replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        data = bytearray(pad) + text + bytearray(1 + pad)
        size = len(text)
    if size and data[pad + size - 1] != NEWLINE:
        data[pad + size] = NEWLINE  # so that every field, the last one too, ends at a separator
        size += 1
    if data.find(b"\0", pad, pad + size) >= 0:
        return None
    buf = np.frombuffer(data, dtype=np.uint8)
    if size and buf[pad : pad + size].max() >= 0x80 and not _plain_utf8(data[pad : pad + size]):
        return None
    ktype = keypoints_type.encode("utf-8")
    parts, lo = [], pad
    while lo < pad + size:
        hi = data.find(b"\n", lo + CHUNK_BYTES, pad + size) + 1 or pad + size
        part = _parse_lines(buf, lo, hi, ktype, table)
        if part is None:
            return None
        parts.append(part)
        lo = hi
    if not parts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    point_id, n_pairs, point, image, keypoint = (np.concatenate(a) for a in list(zip(*parts))[:5])

    # kapture's Observations is a dict by point id, filled in file order: the observations come
    # out grouped by point, the points in order of their first line with a pair (of any type).
    order = None
    with_pairs = point_id[n_pairs > 0]
    if (np.diff(with_pairs) < 0).any():  # kapture writes points in increasing order
        ids, first_line = np.unique(with_pairs, return_index=True)
        order = np.argsort(first_line[np.searchsorted(ids, point)], kind="stable")
        point, image, keypoint = point[order], image[order], keypoint[order]
    if (image < 0).any():
        unknown = np.flatnonzero(image < 0)[0]
        pair = unknown if order is None else order[unknown]  # its index in file order
        offsets = np.cumsum([0] + [len(p[2]) for p in parts])
        k = np.searchsorted(offsets, pair, side="right") - 1  # the chunk holding it
        unknown_pair, name_start, name_end = parts[k][5:]
        j = np.flatnonzero(unknown_pair == pair - offsets[k])[0]
        name = buf[name_start[j] : name_end[j]].tobytes().decode("utf-8")
        raise unknown_image(obs_file, point[unknown], name)
    return point, image, keypoint


def _parse_lines(buf, lo, hi, keypoints_type, table):
    """The lines buf[lo:hi] (whole lines): (point id and number of pairs of each data line; point,
    image, keypoint of each pair of type keypoints_type, image -1 if unknown; and the pair
    indices, name starts and ends of the unknown images), or None if kapture's reader must."""
    sep = np.flatnonzero((buf[lo:hi] == COMMA) | (buf[lo:hi] == NEWLINE)) + lo
    ends_line = buf[sep] == NEWLINE
    start, end = np.concatenate([[lo], sep[:-1] + 1]), sep  # a line's fields are consecutive
    first = np.flatnonzero(np.concatenate([[True], ends_line[:-1]]))  # each line's first field
    n_fields = np.diff(np.append(first, len(sep)))
    comment = buf[start[first]] == ord("#")  # line.startswith('#'): before stripping
    start, end = _strip(buf, start, end)
    blank = (n_fields == 1) & (start[first] == end[first])
    head, n_fields = first[~comment & ~blank], n_fields[~comment & ~blank]
    if (n_fields < 2).any():
        return None  # kapture cannot unpack "point_id, keypoints_type, ..." from it

    # kapture calls int() on every point id and on the keypoint id of every pair, of any type.
    n_pairs = (n_fields - 2) // 2
    pair_line = np.repeat(np.arange(len(head)), n_pairs)
    pair_rank = np.arange(len(pair_line)) - np.repeat(np.cumsum(n_pairs) - n_pairs, n_pairs)
    name_field = head[pair_line] + 2 + 2 * pair_rank
    point_id = _parse_ints(buf, start[head], end[head])
    keypoint = _parse_ints(buf, start[name_field + 1], end[name_field + 1])
    if point_id is None or keypoint is None:
        return None

    typed = _equals(buf, start[head + 1], end[head + 1], keypoints_type)[pair_line]
    name_field = name_field[typed]
    image = _lookup(buf, start[name_field], end[name_field], table)
    unknown = np.flatnonzero(image < 0)
    unknown_name = name_field[unknown]
    return (
        point_id,
        n_pairs,
        point_id[pair_line[typed]],
        image,
        keypoint[typed],
        unknown,
        start[unknown_name],
        end[unknown_name],
    )


def _plain_utf8(raw):
    # kapture opens the file with the locale's encoding; image names are compared here as UTF-8
    if codecs.lookup(locale.getpreferredencoding(False)).name != "utf-8":
        return False
    try:
        return NON_ASCII_SPACE.search(raw.decode("utf-8")) is None
    except UnicodeDecodeError:
        return False


def _strip(buf, start, end):
    """str.strip() of the fields buf[start:end], as new (start, end)."""
    start, end = start.copy(), end.copy()
    for pos, stop, step, at in ((start, end, 1, 0), (end, start, -1, -1)):
        # Whole-array passes while many fields have one more space (kapture writes one after each
        # comma), then only the few that still do: a gather costs more per field than a pass.
        more = (pos != stop) & ASCII_SPACE[buf[pos + at]]
        while 64 * np.count_nonzero(more) > len(more):
            pos += step * more
            more = (pos != stop) & ASCII_SPACE[buf[pos + at]]
        todo = np.flatnonzero(more)
        while len(todo):
            pos[todo] += step
            todo = todo[(pos[todo] != stop[todo]) & ASCII_SPACE[buf[pos[todo] + at]]]
    return start, end


def _windows(buf, start, width):
    """(fields x width) uint8: the ``width`` bytes from each start (buf is zero-padded)."""
    return np.lib.stride_tricks.sliding_window_view(buf, width)[start]


def _parse_ints(buf, start, end):
    """int() of the stripped fields buf[start:end] as int64; None unless each is an optional sign
    and 1 to MAX_DIGITS ASCII digits."""
    sign = buf[start]
    signed = (start < end) & ((sign == ord("-")) | (sign == ord("+")))
    length = end - start - signed
    if len(length) == 0:
        return np.zeros(0, dtype=np.int64)
    if length.min() < 1 or length.max() > MAX_DIGITS:
        return None
    width = int(length.max())
    # right-aligned in ``width`` places, the bytes before each field zeroed: leading zeros
    digits = _windows(buf, end - width, width) - np.uint8(ord("0"))  # a non-digit wraps to > 9
    digits *= np.arange(width) >= width - length[:, None]
    if (digits > 9).any():
        return None
    value = np.zeros(len(start), dtype=np.int64)
    for k in range(width):  # Horner's rule
        value = value * 10 + digits[:, k]
    return np.where(signed & (sign == ord("-")), -value, value)


def _equals(buf, start, end, word):
    """buf[start:end] == word, for each field."""
    same = np.flatnonzero(end - start == len(word))
    for k, byte in enumerate(word):
        same = same[buf[start[same] + k] == byte]
    out = np.zeros(len(start), dtype=bool)
    out[same] = True
    return out


# Odd multipliers mixing a name's 8-byte words into one uint64, the key of a hash table of the
# image names; a field found there is then compared in full, so no collision gives a wrong match.
HASH = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0xD6E8FEB86659FD93], dtype=np.uint64)
KEEP = np.array([(1 << (8 * k)) - 1 for k in range(9)], dtype=np.uint64)  # a word's first k bytes


def _words(buf, start, length, n_words):
    """(fields x n_words) uint64: each field's bytes, zero-padded to 8 * n_words, and their hash."""
    words = _windows(buf, start, 8 * n_words).view(np.uint64)
    for j in range(n_words):
        if length.min(initial=8 * n_words) < 8 * (j + 1):  # else the word is inside every field
            words[:, j] &= KEEP[np.clip(length - 8 * j, 0, 8)]
    return words, words @ HASH[np.arange(n_words) % len(HASH)]


def _name_table(names):
    """(words, hashes, slots, probes) of the image names: an open-addressing hash table, a
    quarter full, with linear probing (a binary search on the hashes costs twice as much per
    field); None if two names share a hash (never seen: kapture's reader is then used)."""
    n_words = max(1, -(-max((len(n) for n in names), default=0) // 8))
    length = np.array([len(n) for n in names], dtype=np.int64)
    buf = np.frombuffer(b"".join(names) + bytes(8 * n_words), dtype=np.uint8)
    words, hashes = _words(buf, np.cumsum(length) - length, length, n_words)
    if len(np.unique(hashes)) < len(names):
        return None
    bits = len(names).bit_length() + 2
    slots, probes = np.full(1 << bits, -1, dtype=np.int64), 1
    for i, h in enumerate(hashes.tolist()):
        for probe in range(len(slots)):
            s = ((h >> (64 - bits)) + probe) % len(slots)
            if slots[s] < 0:
                slots[s], probes = i, max(probes, probe + 1)
                break
    return words, hashes, slots, probes


def _lookup(buf, start, end, table):
    """Index in the image names of each field buf[start:end], -1 for a field that is none of them."""
    words, hashes, slots, probes = table
    if len(hashes) == 0:
        return np.full(len(start), -1, dtype=np.int64)
    length = end - start
    keys, key_hash = _words(buf, start, length, words.shape[1])
    home = (key_hash >> np.uint64(64 - (len(slots).bit_length() - 1))).astype(np.int64)
    index = np.full(len(start), -1, dtype=np.int64)
    todo = np.arange(len(start))
    for probe in range(probes):  # a name is at most ``probes`` slots after its home slot
        name = slots[(home[todo] + probe) % len(slots)]
        hit = (name >= 0) & (hashes[name] == key_hash[todo])
        index[todo[hit]] = name[hit]
        todo = todo[(name >= 0) & ~hit]  # an empty slot ends the search
    found = (index >= 0) & (length <= 8 * words.shape[1])  # a longer field is no name
    for j in range(words.shape[1]):
        found &= words[index, j] == keys[:, j]
    return np.where(found, index, -1)
