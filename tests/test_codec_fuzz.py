"""Decoder fuzz: hostile frames through Codec.decode, judged by an oracle written from the definitions.

Frames: random IDs (the mapped ones, near misses, unrelated), standard/extended, DLC 0..15,
FD lengths up to 64, random payloads, error and remote frames, and mutations of valid
frames (one bit flipped, counter repeated or skipped, checksum off by one, DLC or format
changed, a multiplexer page the DBC does not define).  For every frame the oracle states
what must happen, from the DBC (cantools' own ``Message.decode``), the map, and the
checksums as checksums.py documents them (recomputed here from those definitions, not with
the codec's functions): the codec's verdict must equal it, no exception may escape, a discarded frame may
not touch the role store, an accepted one must store exactly what cantools decodes
(converted by the map) and every stored value is finite and within the map's range.

The default run pushes 10^6 frames (450k through each shipped map, 100k through a
multiplexed one; about 25 s of CPU here); ``-m slow`` runs 2 * 10^6 per map and 5,000
longer hypothesis examples.
"""

import functools
import math
import tomllib
from collections import Counter
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from cantools.database import DecodeError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lateral_can.can.codec import (CHECKSUM, COUNTER, DLC, DUPLICATE, ERROR_FRAME, FORMAT, MULTIPLEXER, NONFINITE,
                                   RANGE, UNMAPPED, Codec)
from lateral_can.can.signal_map import load_interface, parse_signal_map
from test_codec import MUX_DBC, MUX_MAP

ROOT = Path(__file__).resolve().parents[1]
MAPS = {"lateral_can": ROOT / "dbc" / "lateral_can.map.toml", "rav4": ROOT / "dbc" / "toyota_rav4.map.toml"}
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
SEED = 20260404


@functools.cache
def interface(name):
    if name == "mux":
        db = cantools.database.load_string(MUX_DBC)
        return db, parse_signal_map(tomllib.loads(MUX_MAP), db)
    return load_interface(MAPS[name])


# ---- the checksums from their documented definitions (bit by bit, not the codec's tables)

def crc8_j1850_bitwise(data: bytes, crc: int = 0xFF) -> int:
    """CRC-8 SAE J1850: polynomial 0x1D, MSB first, no reflection, init 0xFF, xorout 0xFF."""
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


# The bitwise CRC costs 15 us a frame here, so the fuzz steps through a table built from it:
# one byte b from CRC state s gives the state crc8_j1850_bitwise(bytes([0]), s ^ b) ^ 0xFF.
_CRC_STEP = tuple(crc8_j1850_bitwise(bytes([0]), s) ^ 0xFF for s in range(256))


def lateral_can_check(frame_id: int, data: bytes) -> int:
    crc = 0xFF
    for byte in data[:7]:
        crc = _CRC_STEP[crc ^ byte]
    return crc ^ 0xFF ^ (frame_id & 0xFF)


def toyota_check(frame_id: int, data: bytes) -> int:
    """opendbc's Toyota checksum: length + the ID's bytes + every data byte but the last, mod 256."""
    return (len(data) + sum(frame_id.to_bytes(4, "big")) + sum(data[:-1])) & 0xFF


CHECKS = {"lateral_can": lateral_can_check, "toyota": toyota_check}


def test_reference_checksums_meet_their_definitions():
    assert crc8_j1850_bitwise(b"123456789") == 0x4B                  # the CRC-8/SAE-J1850 check value
    data = bytes(range(0x31, 0x38)) + b"\x00"
    assert lateral_can_check(0x1A0, data) == crc8_j1850_bitwise(data[:7]) ^ 0xA0
    assert toyota_check(0xB4, bytes.fromhex("0000000061016684")) == 0x84   # a real RAV4 SPEED frame


# ---- the oracle

class _Expected:
    """One mapped message as the oracle sees it."""

    def __init__(self, msg, spec, roles, index):
        self.msg = msg
        self.name = msg.name
        self.length = msg.length
        self.extended = msg.is_extended_frame
        self.fd = msg.is_fd
        self.check = CHECKS[spec.checksum_algorithm] if spec.checksum else None
        if spec.checksum:
            ck = msg.get_signal_by_name(spec.checksum)
            assert ck.length == 8 and ck.start % 8 == (0 if ck.byte_order == "little_endian" else 7)
            self.ck_byte = ck.start // 8
            assert self.ck_byte == {"lateral_can": 7, "toyota": msg.length - 1}[spec.checksum_algorithm]
        self.cnt_shift = None
        if spec.counter:
            cnt = msg.get_signal_by_name(spec.counter)
            assert cnt.byte_order == "little_endian"
            self.cnt_shift, self.cnt_mod = cnt.start, 1 << cnt.length
        self.gap = spec.timeout if spec.timeout is not None else min(r.timeout for r in roles)
        self.multiplexer = spec.multiplexer
        self.roles = []
        for r in roles:
            lo, hi = r.range
            tol_lo, tol_hi = 1e-6 * (1 + abs(lo)), 1e-6 * (1 + abs(hi))
            codes = None if r.values is None else set(r.values.values()) | ({r.default} - {None})
            si = sorted((lo * r.scale, hi * r.scale))
            self.roles.append((index[r.name], r.signals, lo, hi, tol_lo, tol_hi, r.scale, r.values, r.default,
                               None if r.multiplexer_ids is None else set(r.multiplexer_ids), codes,
                               si[0] - 1e-9 * (1 + abs(si[0])), si[1] + 1e-9 * (1 + abs(si[1]))))
        self.reset()

    def reset(self):
        self.last = -1
        self.last_t = -math.inf
        self.last_data = b""


class Oracle:
    """What Codec.decode must do with each frame, from the DBC, the map and the checksums'
    definitions; ``check`` asserts the codec did it (and that the store stays sane)."""

    def __init__(self, codec: Codec):
        self.codec = codec
        self.store = codec.store
        smap = codec.map
        self.expected = {}
        for name in smap.input_messages:
            msg = codec.db.get_message_by_name(name)
            roles = [r for r in smap.roles.values() if r.message == name]
            self.expected[msg.frame_id] = _Expected(msg, smap.messages[name], roles, self.store.index)
        self.counts = Counter()
        self.values = list(self.store.values)
        self.times = list(self.store.times)

    def verdict(self, f: can.Message, t: float):
        """The reason the frame must be discarded, or (message, cantools' decode)."""
        if f.is_error_frame:
            return ERROR_FRAME
        e = self.expected.get(f.arbitration_id)
        if e is None:
            return UNMAPPED
        if f.is_extended_id != e.extended or f.is_fd != e.fd or f.is_remote_frame:
            return FORMAT
        data = f.data
        if f.dlc != e.length or len(data) != e.length:
            return DLC
        if e.check is not None and data[e.ck_byte] != e.check(f.arbitration_id, data):
            return CHECKSUM
        if e.cnt_shift is not None:
            if t - e.last_t <= e.gap and bytes(data) == e.last_data:
                return DUPLICATE
            c = (int.from_bytes(data, "little") >> e.cnt_shift) % e.cnt_mod
            in_sequence = e.last < 0 or t - e.last_t > e.gap or c == (e.last + 1) % e.cnt_mod
            e.last, e.last_t, e.last_data = c, t, bytes(data)
            if not in_sequence:
                return COUNTER
        try:
            return e, e.msg.decode(bytes(data), decode_choices=False, allow_excess=False)
        except DecodeError:
            if e.multiplexer is None:
                raise
            return MULTIPLEXER

    def check(self, f: can.Message, t: float, result) -> None:
        v = self.verdict(f, t)
        values, times = self.store.values, self.store.times
        if isinstance(v, str):
            self.counts[v] += 1
            assert (result.accepted, result.reason) == (False, v), (f, result)
            assert values == self.values and times == self.times, f
            return
        e, decoded = v
        self.counts["accepted"] += 1
        assert result.accepted and result.message == e.name, (f, result)
        page = decoded[e.multiplexer] if e.multiplexer else None
        dropped = unsure = False
        new_values, new_times = list(self.values), list(self.times)   # what may change: this message's roles
        for i, signals, lo, hi, tol_lo, tol_hi, scale, table, default, pages, codes, si_lo, si_hi in e.roles:
            if pages is not None and page not in pages:
                assert times[i] == self.times[i] and values[i] is self.values[i], (f, i)
                continue
            total = sum(decoded[s] for s in signals)
            if lo <= total <= hi:
                want = (table.get(int(total), default) if table is not None else total * scale)
                if want is None:
                    dropped = True
                    assert times[i] == self.times[i], (f, i)
                else:
                    assert times[i] == t and abs(values[i] - want) <= 1e-9 * (1 + abs(want)), (f, i, values[i], want)
            elif math.isfinite(total) and lo - tol_lo < total < hi + tol_hi:
                unsure = True            # within the codec's rounding margin at the range's ends
            else:
                dropped = True
                assert times[i] == self.times[i] and values[i] is self.values[i], (f, i, total)
            x = new_values[i] = values[i]
            new_times[i] = times[i]
            if times[i] == t:            # every stored value is finite and in the map's range
                assert math.isfinite(x) and (x in codes if codes is not None else si_lo <= x <= si_hi), (f, i, x)
        if not unsure:
            assert result.reason in ((RANGE, NONFINITE) if dropped else (None,)), (f, result)
        assert values == new_values and times == new_times, f        # no other role touched
        self.values, self.times = new_values, new_times

    def check_stats(self) -> None:
        c = self.codec
        assert c.error_frames == self.counts[ERROR_FRAME] and c.unmapped == self.counts[UNMAPPED]
        rejected = Counter()
        accepted = 0
        for e in self.expected.values():
            st_ = c.stats(e.name)
            rejected.update(st_.rejected)
            accepted += st_.accepted
        assert accepted == self.counts["accepted"]
        for reason in (FORMAT, DLC, CHECKSUM, DUPLICATE, COUNTER, MULTIPLEXER):
            assert rejected[reason] == self.counts[reason], reason
        for e in self.expected.values():     # the whole store: never received, or finite and in range
            for i, *_, codes, si_lo, si_hi in e.roles:
                x = self.store.values[i]
                assert math.isnan(x) and self.store.times[i] == -math.inf or \
                    math.isfinite(x) and (x in codes if codes is not None else si_lo <= x <= si_hi), (e.name, i, x)


# ---- frame generation

RANDOM_MAPPED, RANDOM_ANY, ERROR, REMOTE, VALID, FLIP, REPEAT, SKIP, CK_OFF, DLC_CHANGED, PAGE = range(11)
KIND_P = {RANDOM_MAPPED: 0.25, RANDOM_ANY: 0.27, ERROR: 0.03, REMOTE: 0.03, VALID: 0.14, FLIP: 0.08, REPEAT: 0.04,
          SKIP: 0.04, CK_OFF: 0.04, DLC_CHANGED: 0.06, PAGE: 0.02}
MUTATIONS = (FLIP, REPEAT, SKIP, CK_OFF, DLC_CHANGED, PAGE)
KIND_NAMES = ("random_mapped", "random_any", "error", "remote", "valid", "flip", "repeat", "skip", "checksum_off",
              "dlc_changed", "page")


class Sender:
    """Valid frames of every mapped message (its own Codec: counters in sequence, checksums
    right), with random raw signal values, some outside the map's ranges."""

    def __init__(self, db, smap, rng, pool_size: int):
        """``pool_size``: random value sets per message (and page) that valid frames draw from."""
        self.codec = Codec(db, smap)
        self.messages = []
        for name in smap.input_messages:
            msg = db.get_message_by_name(name)
            spec = smap.messages[name]
            sigs = [s for s in msg.signals
                    if s.name not in (spec.counter, spec.checksum) and not s.is_multiplexer]
            pools = []
            for page in sorted(spec.multiplexer_ids) or [None]:
                on = [s for s in sigs if s.multiplexer_ids is None or page in s.multiplexer_ids]
                raws = rng.integers(0, 1 << 63, size=(pool_size, len(on)), dtype=np.int64).tolist()
                pool = []
                for bits in raws:
                    values = {} if page is None else {spec.multiplexer: page}
                    for s, raw in zip(on, bits):
                        raw &= (1 << s.length) - 1
                        if s.is_signed and raw >> (s.length - 1):
                            raw -= 1 << s.length
                        values[s.name] = raw * s.scale + s.offset
                    pool.append(values)
                pools.append(pool)
            undefined = None
            if spec.multiplexer:
                undefined = [{spec.multiplexer: p} for p in range(1 << msg.get_signal_by_name(spec.multiplexer).length)
                             if p not in spec.multiplexer_ids]
            modulo = 1 << msg.get_signal_by_name(spec.counter).length if spec.counter else 1
            self.messages.append((name, msg.frame_id, msg.length, pools, undefined, modulo))
        self.next_counter: Counter = Counter()

    def frame(self, k: int, pick: int, counter: int | None = None, undefined_page: bool = False) -> bytes:
        """A valid frame of message ``k`` (values from the pool by ``pick``), with the next
        counter or ``counter``."""
        name, _, _, pools, undefined, modulo = self.messages[k]
        if undefined_page:
            values = undefined[pick % len(undefined)]
        else:
            pool = pools[pick % len(pools)]
            values = pool[(pick >> 8) % len(pool)]
        counter = (self.next_counter[name] if counter is None else counter) % modulo
        data = bytes(self.codec.encode_signals(name, values, counter=counter).frame.data)
        self.next_counter[name] = (counter + 1) % modulo
        return data


def near_misses(ids) -> list[int]:
    out = set()
    for i in ids:
        out.update({i - 1, i + 1, i ^ 0x400, i | 0x800, i + 0x100} | {i ^ (1 << b) for b in range(11)})
    return sorted(x for x in out - set(ids) if x >= 0)


class Fuzzer:
    """A receiving Codec, its Oracle and a Sender; ``step`` builds one frame of a kind from a
    few random numbers (reusing one can.Message), decodes it and has the oracle judge it."""

    def __init__(self, name: str, seed: int = SEED, pool_size: int = 1024):
        db, smap = interface(name)
        self.rng = np.random.default_rng(seed)
        self.codec = Codec(db, smap)
        self.oracle = Oracle(self.codec)
        self.sender = Sender(db, smap, self.rng, pool_size)
        self.raw = Codec(db, smap)       # decode_signals, for the hypothesis test
        self.ids = sorted(self.codec.ids)
        outputs = [db.get_message_by_name(m).frame_id for m in smap.output_messages]
        self.near = sorted(set(near_misses(self.ids)) | set(outputs))
        self.msg = can.Message(check=False)
        self.t = 0.0
        self.tally = Counter()

    def reset(self) -> None:
        """Back to a fresh receiver and sender (same value pools)."""
        self.codec.reset()
        self.raw.reset()
        self.sender.codec.reset()
        self.sender.next_counter.clear()
        self.oracle = Oracle(self.codec)
        self.t = 0.0
        self.tally.clear()

    def step(self, k: int, which: int, p0: int, p1: int, p2: int, p3: int, fl: int, payload: bytes,
             dt: float) -> None:
        self.t = t = self.t + dt
        ids, msg, expected = self.ids, self.msg, self.oracle.expected
        msg.is_error_frame = msg.is_remote_frame = False
        if k < VALID:
            fid = ids[which % len(ids)]
            if k == RANDOM_MAPPED:                           # a mapped ID, its format and DLC, random data
                e = expected[fid]
                ext, fd, n_bytes, dlc = e.extended, e.fd, e.length, e.length
            else:
                r = p0 % 3
                ext, fd = bool(fl & 1), bool(fl & 2)
                if r == 1:
                    fid = self.near[p1 % len(self.near)]
                elif r == 2:
                    fid = p1 & (0x1FFFFFFF if ext else 0x7FF)
                n_bytes = FD_LENGTHS[p2 % 16] if fd else p2 % 9
                dlc = n_bytes if fl & 4 or fd else p3 % 16
                if k == ERROR:
                    msg.is_error_frame = True
                elif k == REMOTE:
                    msg.is_remote_frame, n_bytes = True, 0
            msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.dlc = fid, ext, fd, dlc
            msg.data = payload[:n_bytes]
        else:
            sender = self.sender
            kk = which % len(sender.messages)
            sname, fid, length, _, undefined, _ = sender.messages[kk]
            e = expected[fid]
            counter = None
            seen = e.cnt_shift is not None and e.last >= 0 and t - e.last_t <= e.gap  # no resynchronising
            if k == REPEAT and e.last >= 0:
                counter = e.last                                   # what the receiver had last
            elif k == SKIP and e.last >= 0:
                counter = e.last + 2 + p1 % (e.cnt_mod - 2)        # 1 .. modulo - 2 values skipped
            data = sender.frame(kk, p0, counter, k == PAGE and bool(undefined))
            ext, fd, dlc = e.extended, e.fd, length
            if k == FLIP:
                bit = p1 % (8 * length)
                data = bytearray(data)
                data[bit >> 3] ^= 1 << (bit & 7)
            elif k == CK_OFF:
                data = bytearray(data)
                at = e.ck_byte if e.check is not None else length - 1
                data[at] = (data[at] + (1 if p1 & 1 else -1)) & 0xFF
            elif k == DLC_CHANGED:
                r = p1 % 4
                if r == 0:
                    data = data[:p2 % length]                         # truncated, the DLC says so
                    dlc = len(data)
                elif r == 1:
                    data = data + bytes(1 + p2 % (8 - length)) if length < 8 else data[:-1]
                    dlc = len(data)
                elif r == 2:
                    dlc = (length + 1 + p2 % 15) % 16                 # the DLC field lies
                else:
                    ext, fd = (not ext, fd) if p2 & 1 else (ext, not fd)
            msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.dlc, msg.data = fid, ext, fd, dlc, data
        result = self.codec.decode(msg, t)
        self.oracle.check(msg, t, result)
        codec = self.codec                # the messages' fault, kept as a count, against each message's own
        assert codec.faulted_messages() == tuple(m for m in codec.map.input_messages if codec.faulted(m)), msg
        if k in MUTATIONS:
            e = expected[fid]
            visible = {FLIP: e.check is not None, CK_OFF: e.check is not None, REPEAT: seen, SKIP: seen,
                       PAGE: bool(undefined), DLC_CHANGED: True}[k]
            if visible:                  # a mutation the message's framing can see
                self.tally[KIND_NAMES[k]] += 1
                self.tally[f"{KIND_NAMES[k]}_accepted"] += result.accepted
        if k == RANDOM_MAPPED:
            tally = self.tally
            tally["random_mapped"] += 1
            tally["random_accepted"] += result.accepted
            if expected[fid].check is not None:
                tally["random_checksummed"] += 1
                tally["random_checksum_pass"] += result.reason != CHECKSUM

    def run(self, n: int, batch: int = 8192) -> None:
        """``n`` frames, their kinds and numbers drawn in numpy batches."""
        rng, step = self.rng, self.step
        kinds, kp = zip(*KIND_P.items())
        done = 0
        while done < n:
            b = min(batch, n - done)
            kind = rng.choice(kinds, size=b, p=kp).tolist()
            which = rng.integers(0, 1 << 30, size=b).tolist()
            pick = rng.integers(0, 1 << 30, size=(b, 4)).tolist()
            flags = rng.integers(0, 16, size=b).tolist()
            dts = np.where(rng.random(b) < 2e-3, 0.2, 1e-4).tolist()    # now and then a silence
            payload = rng.integers(0, 256, size=b * 64, dtype=np.uint8).tobytes()
            for i in range(b):
                p0, p1, p2, p3 = pick[i]
                step(kind[i], which[i], p0, p1, p2, p3, flags[i], payload[i * 64:i * 64 + 64], dts[i])
            done += b
        self.oracle.check_stats()


# 10^6 frames in the default run: 450k through each shipped map, 100k through the multiplexed one
FRAMES = {"lateral_can": 450_000, "rav4": 450_000, "mux": 100_000}


def assert_chance(fz: Fuzzer) -> None:
    """Random data on a mapped ID with the right format and DLC passes an 8-bit checksum with
    p = 1/256: the passes k ~ Binomial(n, 1/256), asserted within 5 sigma of n/256."""
    tally = fz.tally
    n, k = tally["random_checksummed"], tally["random_checksum_pass"]
    mean, sigma = n / 256, math.sqrt(n * (1 / 256) * (255 / 256))
    assert n >= 10_000 and abs(k - mean) <= 5 * sigma, (n, k, mean, sigma)
    unprotected = tally["random_mapped"] - n
    if fz.codec.map.name.startswith("lateral-can"):
        # checksum and counter on every message: only checksum passes can get in
        assert unprotected == 0 and tally["random_accepted"] <= k
    elif fz.codec.map.name.startswith("Toyota"):
        # no counters; KINEMATICS, STEER_ANGLE_SENSOR and WHEEL_SPEEDS carry no checksum either:
        # every well-formed frame of theirs is taken (range checks and plausibility must judge them)
        assert tally["random_accepted"] == unprotected + k


def assert_mutations_refused(fz: Fuzzer) -> None:
    """Mutations the framing can see never get in: a flipped bit or a checksum off by one on a
    message with a checksum (CRC-8 and the 8-bit sum both catch every single-bit error), a
    changed DLC or format, an undefined page, and a repeated or skipped counter (unless the
    message was silent longer than its timeout, where any counter resynchronises)."""
    tally = fz.tally
    for k in MUTATIONS:
        assert tally[f"{KIND_NAMES[k]}_accepted"] == 0, (KIND_NAMES[k], tally)
    assert tally["flip"] > 0 and tally["dlc_changed"] > 0


@pytest.mark.parametrize("name", sorted(FRAMES))
def test_decoder_fuzz(name):
    fz = Fuzzer(name)
    fz.run(FRAMES[name])
    counts = fz.oracle.counts
    assert sum(counts.values()) == FRAMES[name]
    reasons = [ERROR_FRAME, UNMAPPED, FORMAT, DLC, CHECKSUM] + ([COUNTER] if name != "rav4" else []) + \
        ([MULTIPLEXER] if name == "mux" else [])
    assert all(counts[r] > FRAMES[name] / 100 for r in reasons), counts
    assert counts["accepted"] > FRAMES[name] / 20
    assert_chance(fz)
    assert_mutations_refused(fz)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(FRAMES))
def test_decoder_fuzz_long(name):
    fz = Fuzzer(name, seed=SEED + 1)
    fz.run(2_000_000)
    assert_chance(fz)
    assert_mutations_refused(fz)


# ---- hypothesis: short structured sequences (kinds, IDs, flags, payloads, timing) on all three maps

@functools.cache
def fuzzer(name: str) -> Fuzzer:
    return Fuzzer(name, pool_size=64)


U30 = st.integers(0, (1 << 30) - 1)
FRAME = st.tuples(st.sampled_from(sorted(KIND_P)), U30, U30, U30, U30, U30, st.integers(0, 15),
                  st.binary(max_size=64).map(lambda b: b + bytes(64 - len(b))),
                  st.sampled_from([1e-4, 0.003, 0.02, 0.2]))
NAMES = st.sampled_from(["lateral_can", "rav4", "mux"])


def run_frames(name, frames):
    """Decode and judge each frame; the same frames through decode_signals (what an EPS or
    the emulator uses, outputs included) never raise and agree with cantools when accepted."""
    fz = fuzzer(name)
    fz.reset()
    db = fz.codec.db
    for spec in frames:
        fz.step(*spec)
        result, values = fz.raw.decode_signals(fz.msg, fz.t)
        assert (values is not None) == result.accepted
        if values is not None:
            assert values == db.get_message_by_frame_id(fz.msg.arbitration_id).decode(
                bytes(fz.msg.data), decode_choices=False, allow_excess=False)
    fz.oracle.check_stats()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=NAMES, frames=st.lists(FRAME, min_size=1, max_size=80))
def test_structured_frames(name, frames):
    run_frames(name, frames)


@pytest.mark.slow
@settings(max_examples=5_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=NAMES, frames=st.lists(FRAME, min_size=1, max_size=200))
def test_structured_frames_long(name, frames):
    run_frames(name, frames)
