"""Delay sequences: Table 1's statistics, the shapes of figures 2-4, determinism, and the spec errors."""

import zlib

import numpy as np
import pytest

from canloop import paper
from canloop.config.delays import parse_delay
from canloop.config.distributions import seeded_rngs
from canloop.errors import InputError

H = paper.H_S


@pytest.mark.parametrize("name", ["rd75", "rd100", "norm", "gam", "invgam"])
def test_statistics_match_table_1(name):
    v = parse_delay(name).values(200_000, seed=11)
    pub = paper.PUBLISHED[name]
    # Table 1 prints the mean to the ms and the std to 0.01 s; rd75/rd100 are pinned by their intervals
    # (0.375 h = 123.75 ms, 0.5 h = 165 ms) where the paper prints 125 and 166 (one 122-sample run: its mean
    # alone scatters by 0.07 / sqrt(122) = 6 ms).
    assert v.mean() * 1000 == pytest.approx(pub.mean_ms, abs=2.0)
    assert v.std() == pytest.approx(pub.std_s, abs=0.0055)
    assert v.min() >= 0.0 and v.max() < H + 1e-12


def test_shapes_of_figures_2_to_4():
    n = 100_000
    rd75 = parse_delay("rd75").values(n, 1)
    assert rd75.max() <= 0.75 * H
    hist, _ = np.histogram(parse_delay("rd100").values(n, 1), bins=10, range=(0, H))
    assert hist.min() > 0.9 * n / 10  # flat
    gam = parse_delay("gam").values(n, 1)
    assert np.mean(gam < H / 2) > 0.9  # "mainly concentrated inside [0, h/2]"
    invgam = parse_delay("invgam").values(n, 1)
    assert np.mean(invgam > H / 2) > 0.9  # "concentrated in the upper part"
    norm = parse_delay("norm").values(n, 1)
    assert np.median(norm) == pytest.approx(H / 2, abs=0.002)  # centred in h/2


def test_seeded_and_reproducible_to_the_bit():
    a = parse_delay("invgam").values(500, seed=3)
    b = parse_delay("invgam").values(500, seed=3)
    c = parse_delay("invgam").values(500, seed=4)
    assert a.tobytes() == b.tobytes()
    assert not np.array_equal(a, c)


def test_the_seeds_of_a_block_seeded_at_once_give_numpys_own_streams():
    # seeded_rngs hashes every seed's entropy at once; numpy's SeedSequence, one seed at a time, is the reference
    # (the seeds at the edges of one entropy word, and beyond it, where numpy's own SeedSequence is taken)
    seeds = [0, 1, 2, 249, 12345, 2**31, 2**32 - 1, 2**32, 2**40 + 7] + list(range(1000, 1300))
    for name in ["rd75", "rd100", "norm", "gam", "invgam", "uniform", "normal", "gamma", "invgamma"]:
        for seed, rng in zip(seeds, seeded_rngs(name, seeds)):
            reference = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(name.encode())]))
            assert rng.random(8).tobytes() == reference.random(8).tobytes(), (name, seed)
            assert rng.normal(size=3).tobytes() == reference.normal(size=3).tobytes(), (name, seed)
    assert seeded_rngs("rd100", []) == []


def test_many_seeds_at_once_are_each_seeds_sequence_to_the_bit(tmp_path):
    trace = tmp_path / "trace.txt"
    trace.write_text("0.1\n0.45\n0.05\n")
    seeds = [0, 7, 3, 250, 2**32 + 1]
    for spec in ["ref", "rd75", "rd100", "norm", "gam", "invgam", "const:0.1", f"file:{trace}",
                 "uniform:0.15,0.05", "normal:0.1,0.03", "gamma:0.2,0.05", "invgamma:0.2,0.05", "normal:0.1,0.0"]:
        seq = parse_delay(spec)
        together = seq.values_of_seeds(61, seeds, H)
        assert together.shape == (len(seeds), 61)
        for seed, row in zip(seeds, together):
            assert row.tobytes() == seq.values(61, seed, H).tobytes(), (spec, seed)
        assert seq.values_of_seeds(61, [], H).shape == (0, 61)



def test_every_sequence_draws_from_its_own_stream():
    """Two sequences with the same seed must not share one random stream. A shared stream would make rd75 exactly
    0.75 rd100 (both are a scaled uniform) and invgam h minus a gam-like draw: samples of two sequences would be
    strongly correlated. Independent streams: sample correlation within 5 sigma of 0 (1/sqrt(n) each)."""
    n = 20_000
    names = ["rd75", "rd100", "norm", "gam", "invgam"]
    draws = {name: parse_delay(name).values(n, seed=3) for name in names}
    assert not np.allclose(draws["rd75"] / 0.75, draws["rd100"])
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            rho = np.corrcoef(draws[a], draws[b])[0, 1]
            assert abs(rho) < 5 / np.sqrt(n), (a, b, rho)
    # and one sequence's seeds are independent streams too
    rho = np.corrcoef(parse_delay("rd100").values(n, 3), parse_delay("rd100").values(n, 4))[0, 1]
    assert abs(rho) < 5 / np.sqrt(n)


def test_ref_and_const():
    assert np.all(parse_delay("ref").values(5) == 0)
    np.testing.assert_array_equal(parse_delay("const:0.5").values(3), [0.5, 0.5, 0.5])


def test_file_trace_plain_and_csv(tmp_path):
    plain = tmp_path / "tau.txt"
    plain.write_text("0.1\n0.2\n\n0.3\n")
    np.testing.assert_allclose(parse_delay(f"file:{plain}").values(5), [0.1, 0.2, 0.3, 0.1, 0.2])
    table = tmp_path / "tau.csv"
    table.write_text("t,tau_s\n0,0.05\n0.33,0.07\n")
    np.testing.assert_allclose(parse_delay(f"file:{table}#tau_s").values(2), [0.05, 0.07])


@pytest.mark.parametrize(
    "spec,fragment",
    [
        ("rd50", "unknown"),
        ("const:abc", "const:SECONDS"),
        ("const:-1", "const:SECONDS"),
        ("file:/nonexistent/tau.txt", "cannot read"),
    ],
)
def test_bad_specs_name_themselves(spec, fragment):
    with pytest.raises(InputError) as err:
        parse_delay(spec)
    assert spec in str(err.value) and fragment in str(err.value)


def test_bad_file_contents(tmp_path):
    f = tmp_path / "bad.txt"
    f.write_text("0.1\nfast\n")
    with pytest.raises(InputError, match="line 2"):
        parse_delay(f"file:{f}")
    g = tmp_path / "multi.csv"
    g.write_text("a,b\n1,2\n")
    with pytest.raises(InputError, match="#COLUMN"):
        parse_delay(f"file:{g}")
    with pytest.raises(InputError, match="no column 'c'"):
        parse_delay(f"file:{g}#c")
