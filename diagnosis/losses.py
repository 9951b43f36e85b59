"""Lost updates without t_act: the decoder.

A lost update k keeps the last applied input on [t_k, t_{k+1}), an input pulse of one period; decoded by a beam
search over the lost/applied sequences (:func:`_decode_beam`, the objective the residual sum of squares
/ 2 sigma^2 plus the Bernoulli prior's log((1-p)/p) per loss), alternated with re-estimating p, sigma and the
other causes' linear parameters (:func:`search_loss`), the best pass's decisions then taken again by blocks of
neighbours on the whole residual (:func:`_reconsider`). A loss is only visible where the input's change is large
against the noise; the rate is counted over those samples. For held-out prediction the losses of the whole
record are decoded with the rate and noise variance held (:func:`decode_with`).

Contract: :func:`search_loss` returns the model with ``packet_loss`` holding ``lost`` (one bool per sample), its
``rate`` over the visible updates, ``n_lost``, ``n_opp``, the prior rate and the noise variance.

May import: numpy, :mod:`.model`, :mod:`.fitting`. Imported by: :mod:`.searches`.
"""

from __future__ import annotations

import math

import numpy as np

from .fitting import one_step_prediction
from .model import Context, Evaluation, Model, sample_count, design, evaluate, hold, plant_input, Timing


def _loss_setup(ctx: Context, model: Model, mask, lookahead: int):
    rest = model.without("packet_loss")
    ev0 = evaluate(ctx, rest, mask, re=False)
    w = plant_input(ctx, rest)
    du_scale = ev0.coef("gain_mismatch", "gain_ratio") if "gain_mismatch" in rest else 1.0
    pulse = np.zeros(ctx.n)
    pulse[0] = 1.0
    p_imp = du_scale * Timing(ctx, rest).simulate(pulse)
    return ev0, w, p_imp, float(np.sum(p_imp[1:lookahead + 1] ** 2))


def _residual_given_losses(ctx: Context, model: Model, w: np.ndarray, ev: Evaluation, lookahead: int):
    """The decoder's starting residual and pulse response with the linear parameters (initial state, gain, bias,
    load magnitude) of ``ev``, a fit that holds the decoded losses: y minus the model's output without losses,
    and the gain's input pulse. The fit without any loss (:func:`_loss_setup`) takes its initial state and gain
    from a misfit that lost updates make large (in closed loop the controller's input departs far from what the
    plant got), and decoded against that residual the losses stay hidden."""
    rest = model.without("packet_loss")
    timing = Timing(ctx, rest)
    base, cols, _ = design(ctx, rest, timing.simulate(w))
    r0 = ctx.y - (base + np.column_stack(cols) @ ev.lf.coef)
    pulse = np.zeros(ctx.n)
    pulse[0] = 1.0
    p_imp = (ev.coef("gain_mismatch", "gain_ratio") if "gain_mismatch" in rest else 1.0) * timing.simulate(pulse)
    return r0, p_imp, float(np.sum(p_imp[1:lookahead + 1] ** 2))


def equation_error_variance(ctx: Context, ev: Evaluation, mask=None) -> float:
    """An upper bound on the measurement noise's variance that a model's misfit does not inflate by its
    accumulation: the mean square of the ARX one-step prediction error around the model (eqs. 20-21, measured
    past outputs), divided by the noise's gain through it, 1 + sum a_i^2 (white noise v(k) enters that error as
    v(k) - sum a_i v(k - i)). The output error's mean square (the model simulated from the record's start) holds
    every earlier misfit the plant still rings with; the one-step error holds each misfit once."""
    a = np.asarray(ctx.plant.a, float)
    e1 = (ctx.y - one_step_prediction(a, ctx.y, ev.yhat))[ctx.plant.order:]
    if mask is not None:
        e1 = e1[mask[ctx.plant.order:]]
    return float(np.mean(e1 ** 2)) / (1.0 + float(np.sum(a ** 2))) if e1.size else math.inf

BEAM = 32


def _decode_pass(ctx: Context, w, p_imp, energy, r0, sigma2, rate, use, reconsider: bool = True, beams=None):
    """One pass of the decoder: the beam search (:func:`_decode_beam`), then, with ``reconsider``, the block
    decoder (:func:`_reconsider`). An update is a candidate where its change stands out of the noise: the change
    squared times the pulse response's energy over the look-ahead (``energy``) above 9 sigma^2. Returns (lost,
    the visible updates: opportunities). ``beams``: a dict of the beam searches run so far on these ``w`` and
    ``use`` (keyed by the identity of ``r0`` and ``p_imp`` and the values of the rest; filled in)."""
    key = (id(r0), id(p_imp), energy, sigma2, rate)
    if beams is not None and key in beams:
        lost, r = beams[key][2]
    else:
        lost, r = _decode_beam(ctx, w, p_imp, energy, r0, sigma2, rate, use)
        if beams is not None:
            beams[key] = (r0, p_imp, (lost, r))  # the arrays kept alive with it: their ids stay their own
    if reconsider:
        return _reconsider(w, p_imp, energy, r, lost, sigma2, 2 * sigma2 * math.log((1 - rate) / rate), use)
    wk = hold(w, lost)
    dw = np.concatenate([[0.0], wk[:-1]]) - w
    opportunities = (dw != 0.0) & (dw * dw * energy > 9 * sigma2)
    opportunities[0] = opportunities[-1] = False
    return lost, opportunities


def _decode_beam(ctx: Context, w, p_imp, energy, r0, sigma2, rate, use, beam: int = BEAM,
                 quiet_runs: bool = True):
    """The lost/applied decisions by a beam search over the record (the M-algorithm of sequence detection on
    channels with memory): the ``beam`` best decision sequences so far are kept, each with its own residual; at
    update k every sequence in which the change k shows (as in :func:`_decode_pass`) branches into "applied" and
    "lost", and sample k + 1, the first the decision moves, is added to each one's objective (residual sum of
    squares / 2 sigma^2 + log((1 - p) / p) per loss) before the best ``beam`` are kept. A loss moves the output
    most three to five samples later, and a run of losses shows only together: the greedy pass must decide each
    update alone from a look-ahead that takes the later updates as applied. With ``beam`` = 2^5, every
    assignment of the last five decisions is kept until the samples that show them are in (the five of the
    block decoder, :func:`_reconsider`). Returns (lost, the residual given them). ``quiet_runs`` False: every
    update taken one at a time (the same result, to the bit; for the tests)."""
    n = ctx.n
    prior = math.log((1 - rate) / rate)
    scale = 1.0 / (2 * sigma2)
    visible_min = 9 * sigma2  # delta^2 energy above it: a change that shows (only ever for delta != 0)
    # each sequence's residual from sample k + 1 on (the samples before are never read again: the chosen
    # sequence's whole residual is made once at the end)
    R = np.empty((2 * beam, n))
    R[0] = r0
    held = np.empty(2 * beam)  # the input each sequence holds after its last applied update
    held[0] = w[0]
    cost = np.zeros(2 * beam)
    m = 1
    # per update that branched: (k, the sequences before it, which of them branched, which were kept or None);
    # sequence i < m0 after it declared k applied and came from sequence i, i >= m0 declared it lost and came
    # from b[i - m0]
    trail = []
    # where every sequence holds the same input (after an update none of them branched on, each holds it), update
    # k shows for all or none of them: for none where the input's own change there does not show (``steady``, the
    # same numbers as delta below). A run of such updates is taken at once, each sample's term added in turn (a
    # cumulative sum adds in order: the same bits as one step at a time); in open loop, most of the record
    dw = w[:n - 2] - w[1:n - 1]
    steady = np.concatenate([[False], ~(dw * dw * energy > visible_min) & quiet_runs]).tolist()  # [k]: k shows not
    quiet_to = [0] * n  # [k]: the first update from k on that shows (n - 1: none before the record's end)
    nxt = n - 1
    for k in range(n - 2, 0, -1):
        nxt = nxt if steady[k] else k
        quiet_to[k] = nxt
    uniform = True  # every sequence holds held[0] (one sequence, or after an update none branched on)
    k = 1
    while k < n - 1:
        if uniform and steady[k]:
            k2 = quiet_to[k]  # updates k .. k2 - 1: none branches; samples k + 1 .. k2 read
            terms = scale * R[:m, k + 1:k2 + 1] ** 2
            terms[:, ~use[k + 1:k2 + 1]] = 0.0  # a sample the objective leaves out adds nothing (x + 0.0 is x)
            cost[:m] = np.cumsum(np.concatenate([cost[:m, None], terms], axis=1), axis=1)[:, -1]
            held[:m] = w[k2 - 1]
            k = k2
            continue
        delta = held[:m] - w[k]
        b = (delta * delta * energy > visible_min).nonzero()[0]
        nb = b.size
        if nb:
            m1 = m + nb
            if nb == m:  # every sequence branches (in closed loop, mostly): its rows as they are, not gathered
                np.subtract(R[:m, k + 1:], delta[:, None] * p_imp[None, 1:n - k], out=R[m:m1, k + 1:])
                held[m:m1] = held[:m]
                np.add(cost[:m], prior, out=cost[m:m1])
            else:
                np.subtract(R[b, k + 1:], delta[b, None] * p_imp[None, 1:n - k], out=R[m:m1, k + 1:])
                held[m:m1] = held[b]
                np.add(cost[b], prior, out=cost[m:m1])
            m0, m = m, m1
            held[:m0] = w[k]
            uniform = False
        else:
            held[:m] = w[k]
            uniform = True
        if use[k + 1]:
            cost[:m] += scale * R[:m, k + 1] ** 2
        if nb:
            keep = None
            if m > beam:
                keep = cost[:m].argpartition(beam - 1)[:beam]
                R[:beam, k + 1:] = R[keep, k + 1:]
                held[:beam], cost[:beam] = held[keep], cost[keep]
                m = beam
            trail.append((k, m0, b, keep))
        k += 1
    j = int(np.argmin(cost[:m]))
    lost = np.zeros(n, bool)
    for k, m0, b, keep in reversed(trail):
        i = int(keep[j]) if keep is not None else j
        lost[k] = i >= m0
        j = int(b[i - m0]) if i >= m0 else i
    # the chosen sequence's residual: its losses' pulses taken off r0 in turn, as the search took them off (the
    # same operations on the same numbers: the same bits as the row the search kept)
    r = r0.copy()
    last = w[0]  # the input held: the last applied update's
    for k in range(1, n - 1):
        if lost[k]:
            np.subtract(r[k + 1:], (last - w[k]) * p_imp[1:n - k], out=r[k + 1:])
        else:
            last = w[k]
    return lost, r


def _reconsider(w, p_imp, energy, r, lost, sigma2, cost, use, sweeps: int = 4, block_size: int = 5):
    """Iterated conditional modes after the greedy pass, by blocks: the lost/applied decisions of each run of
    ``block_size`` consecutive candidate updates (visible, or decided lost) are taken again together, every
    assignment of them tried with all the other decisions held, on the whole residual rather than a look-ahead
    window, until a sweep changes none. The greedy pass decides update k before it has seen what the later ones
    explain: in closed loop, where the input changes at every sample, losses at k + 1 and k + 2 show partly as
    losses at k and k + 3, and no change of one decision alone undoes that. An assignment is kept only when it
    lowers the objective (residual sum of squares / 2 sigma^2 + the Bernoulli prior's log((1 - p) / p) per
    loss), so the pass's result can only improve. Returns (lost, the visible updates: opportunities).

    A block whose assignment stood (no better one) is not tried again while nothing it reads has changed: the
    decisions from the last applied update before it to the first applied one after it, the held input and the
    residual from its first sample to where its pulse responses end. A sweep then tries again only the blocks
    near a change, and the last sweep (the one that changes nothing) costs almost nothing; what is decided is the
    same, to the bit (the skipped tries would read the same numbers and keep the same assignment)."""
    n = w.size
    lost, r = lost.copy(), r.copy()
    # the output's change for an input change dw held over sample i is dw p_imp[t - i]; cut where the pulse's
    # response has died away (1e-8 of its energy), or at the record's end (an integrating plant's never does)
    tail = np.cumsum(p_imp[::-1] ** 2)[::-1]
    span = min(int(np.searchsorted(-tail, -1e-8 * tail[0])) + 1, n) if tail[0] > 0 else n
    toeplitz: dict[int, np.ndarray] = {}

    def response(rows: int, cols: int) -> np.ndarray:
        """The output's change at sample b0 + t for an input change at b0 + i: [t, i] = p_imp[t - i]."""
        if cols not in toeplitz:
            lags = np.arange(cols + span)[:, None] - np.arange(cols)[None, :]
            toeplitz[cols] = np.where((lags >= 0) & (lags < span), p_imp[np.clip(lags, 0, span - 1)], 0.0)
        return toeplitz[cols][:rows]
    wk = hold(w, lost)
    bits = (np.arange(1 << block_size)[:, None] >> np.arange(block_size)[None, :]) & 1  # assignment x position
    # per block length: every assignment (True: lost), its transpose negated (applied) and its count of losses
    assignments = {}
    for size in range(1, block_size + 1):
        codes = bits[:1 << size, :size].astype(bool)
        assignments[size] = (codes, ~codes.T, codes.sum(axis=1))

    def visible_all() -> np.ndarray:
        """Whether each update k in 1 .. n - 2 shows (its change from the input held before it, squared times the
        pulse response's energy, above 9 sigma^2), all at once."""
        dw = w[1:n - 1] - wk[:n - 2]
        return (dw != 0.0) & (dw * dw * energy > 9 * sigma2)

    # whether use holds every sample of [i0, i1): the count of samples it leaves out, cumulated
    left_out = np.concatenate([[0], np.cumsum(~use)]).tolist()

    sources: dict[tuple, np.ndarray] = {}

    def held_rows(block, b0, stop) -> np.ndarray:
        """[i, a]: which input sample b0 + i holds under assignment a, as a row of ``inputs`` (0: the one held
        before the block, j: update b0 + j - 1's), the last update applied up to it. The same for every block of
        the same shape, its decisions' places and ``stop``: the updates between them are applied (every lost one
        is a candidate, and only candidates change), those after the last up to ``stop`` lost (``stop``'s
        definition)."""
        key = (tuple(k - b0 for k in block), stop - b0)
        rows = sources.get(key)
        if rows is None:
            codes, applied_codes, _ = assignments[len(block)]
            applied = np.zeros((key[1], codes.shape[0]), bool)
            applied[:key[0][-1]] = True
            applied[list(key[0]), :] = applied_codes
            rows = sources[key] = np.maximum.accumulate(
                np.where(applied, np.arange(1, stop - b0 + 1)[:, None], 0), axis=0)
        return rows

    def best_assignment(block):
        """The best lost/applied assignment of the block's decisions, its change of the objective, what applying
        it changes, and the samples [lo, hi) the answer was read from."""
        b0 = block[0]
        stop = block[-1] + 1
        while stop < n and lost_list[stop]:
            stop += 1
        codes, _, n_lost = assignments[len(block)]
        last = b0 - 1  # the last update applied before the block (-1: none)
        while last >= 0 and lost_list[last]:
            last -= 1
        inputs = np.empty(stop - b0 + 1)  # the input held before the block, then each update's
        inputs[0] = w[last] if last >= 0 else 0.0
        inputs[1:] = w[b0:stop]
        held = inputs[held_rows(block, b0, stop)]
        dW = held - wk[b0:stop, None]
        i1 = min(n, stop + span)
        dY = response(i1 - b0, stop - b0) @ dW
        seg = r[b0:i1, None]
        gain = 2 * seg * dY - dY * dY
        if left_out[i1] != left_out[b0]:  # samples the objective leaves out (a fold held out) count 0
            gain = np.where(use[b0:i1, None], gain, 0.0)
        drop = gain.sum(axis=0)
        extra = n_lost - sum(lost_list[k] for k in block)
        change = (-drop + cost * extra) / (2 * sigma2)
        a = int(change.argmin())
        read = (max(last, 0), max(i1, stop + 1))
        return change[a], codes[a], dY[:, a], held[:, a], (b0, stop, i1), read

    taken: list[tuple[int, int]] = []  # the samples [b0, i1) each assignment taken changed, in turn
    stood: dict[tuple[int, ...], tuple[int, int, int]] = {}  # block -> (len(taken) then, the samples it read)

    def still_stands(key) -> bool:
        if key not in stood:
            return False
        since, lo, hi = stood[key]
        return all(c1 <= lo or c0 >= hi for c0, c1 in taken[since:])

    for _ in range(sweeps):
        changed = False
        lost_list = lost.tolist()
        seen = (np.flatnonzero(lost[1:n - 1] | visible_all()) + 1).tolist()
        for start in range(len(seen)):
            block = seen[start:start + block_size]
            key = tuple(block)
            if still_stands(key):
                continue
            change, code, dy, held, (b0, stop, i1), read = best_assignment(block)
            if change < -1e-9:
                lost[block] = code
                lost_list = lost.tolist()
                wk[b0:stop] = held
                r[b0:i1] -= dy
                taken.append((b0, i1))
                changed = True
            else:
                stood[key] = (len(taken), *read)
        if not changed:
            break
    opportunities = np.zeros(n, bool)
    opportunities[1:n - 1] = visible_all()
    return lost, opportunities


def search_loss(ctx: Context, model: Model, mask, lookahead: int = 6, passes: int = 8, tol: float = 0.05) -> Model:
    """The lost/applied decisions (:func:`_decode_beam`) given the other causes, alternated with re-estimating
    the rate, the noise variance and the other causes' linear parameters (the residual the next pass decodes is
    the one given the losses decoded so far: :func:`_residual_given_losses`) while a pass raises the likelihood
    by ``tol`` (the coordinate descent's of :func:`fit_model`; ``passes`` at most), then the best pass once more
    with the block decoder (:func:`_reconsider`). The first pass's noise variance is the smaller of the output
    error's and the equation error's bound (:func:`equation_error_variance`): the output error's is the misfit of
    every loss not yet decoded, and with it as the noise no loss stands out of it."""
    n = ctx.n
    ev0, w, p_imp, energy = _loss_setup(ctx, model, mask, lookahead)
    r0 = ctx.y - ev0.yhat
    sigma2 = max(min(ev0.lf.rss / sample_count(ctx, mask), equation_error_variance(ctx, ev0, mask)), 1e-12)
    rate = 0.2
    use = np.ones(n, bool) if mask is None else mask

    beams: dict = {}  # the best pass's beam search, run again with the block decoder: run once

    def decoded(state, reconsider):
        r0, p_imp, energy, sigma2, rate = state
        lost, opportunities = _decode_pass(ctx, w, p_imp, energy, r0, sigma2, rate, use, reconsider=reconsider,
                                           beams=beams)
        n_opp = int(opportunities[use].sum())
        n_lost = int((lost & opportunities)[use].sum())
        trial = model.with_("packet_loss", lost=lost, rate=float(n_lost / max(n_opp, 1)), n_lost=n_lost,
                            n_opp=n_opp, prior_rate=rate, sigma2=sigma2)
        return trial, evaluate(ctx, trial, mask, re=False), n_lost, n_opp

    state = (r0, p_imp, energy, sigma2, rate)
    best_state, best_ll = state, -math.inf
    for _ in range(passes):
        trial, ev, n_lost, n_opp = decoded(state, False)
        if ev.loglik < best_ll + tol:
            break
        best_state, best_ll = state, ev.loglik
        rate = min(max(n_lost / max(n_opp, 1), 0.5 / max(n_opp, 1)), 0.6)
        state = (*_residual_given_losses(ctx, model, w, ev, lookahead), max(ev.lf.rss / sample_count(ctx, mask), 1e-12), rate)
    trial, ev, _, _ = decoded(best_state, True)
    return trial.with_("packet_loss", sigma2=max(ev.lf.rss / sample_count(ctx, mask), 1e-12))


def decode_with(ctx: Context, model: Model, lookahead: int = 6) -> Model:
    """The lost updates of the whole record decoded with the model's rate and noise variance held (fitted
    elsewhere): for held-out prediction, where which updates were lost is a latent fact of the record to be read
    from its data (as a measured t_act gives it), and the rate a parameter that has to generalise. Decoded twice,
    the second time against the residual given the first pass's losses (:func:`_residual_given_losses`)."""
    ev0, w, p_imp, energy = _loss_setup(ctx, model, None, lookahead)
    n_opp = max(int(model.get("packet_loss", "n_opp", 0)), 1)
    rate = min(max(float(model.get("packet_loss", "rate", 0.0)), 0.5 / n_opp), 0.6)
    sigma2 = float(model.get("packet_loss", "sigma2", max(ev0.lf.rss / ctx.n, 1e-12)))
    r0 = ctx.y - ev0.yhat
    prior = math.log((1 - rate) / rate)
    best, best_cost = None, math.inf
    for _ in range(2):
        lost, _ = _decode_pass(ctx, w, p_imp, energy, r0, sigma2, rate, np.ones(ctx.n, bool))
        ev = evaluate(ctx, model.with_("packet_loss", lost=lost), None, re=False)
        cost = ev.lf.rss / (2 * sigma2) + prior * int(lost.sum())  # the decoder's objective
        if cost < best_cost:
            best, best_cost = lost, cost
        r0, p_imp, energy = _residual_given_losses(ctx, model, w, ev, lookahead)
    return model.with_("packet_loss", lost=best)
