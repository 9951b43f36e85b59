"""``canloop diagnose --html FILE``: the diagnosis as one self-contained HTML page.

One file a browser opens without a network or a second file: the figures of :mod:`.plots` embedded as
PNG data URIs, the named causes in order of their gain with their estimates and 95 % intervals, the other
explanation the record cannot tell from them (``alternative``), the minor effects and why they are not named, the
ranking of every cause alone, the held-out gain (over the nominal model and over each single-cause model) and the
control gain, the selection rule with its thresholds, and the notes.
Written to a temporary file beside the target and renamed into place, so a failure leaves nothing behind.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 72em; color: #222; line-height: 1.4 }
h1 { font-size: 1.5em } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ccc }
table { border-collapse: collapse; margin: 0.5em 0 } td, th { border: 1px solid #ccc; padding: 0.25em 0.6em }
th { background: #f0f0f0; text-align: left } td.num { text-align: right; font-variant-numeric: tabular-nums }
.cause { font-size: 1.3em; font-weight: bold } .none { color: #2a7a2a } .named { color: #a33 }
img { max-width: 100%; border: 1px solid #ddd } .small { color: #666; font-size: 0.9em }
"""


def _e(value) -> str:
    return html.escape(str(value))


def _num(v, fmt: str = ".4g") -> str:
    if v is None:
        return "-"
    return format(v, fmt)


def _estimate_cells(est: dict, iv: dict) -> str:
    from canloop.diagnosis.render import estimate_text

    return "<br>".join(_e(estimate_text(k, v, iv.get(k) or None)) for k, v in est.items()) or "-"


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def render_html(report: dict, arrays: dict) -> str:
    from .plots import figures

    inp = report["input"]
    sig = report["selection"]["significance"]
    g = report["gain"]["prediction"]
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           f"<title>canloop diagnose: {_e(Path(str(report['source'])).name)}</title>",
           f"<style>{STYLE}</style></head><body>",
           f"<h1>canloop diagnose: {_e(report['source'])}</h1>",
           f"<p class=small>{inp['samples']} samples, h = {inp['h_s'] * 1e3:.4g} ms, {inp['duration_s']:.1f} s, "
           f"{'closed' if inp['closed_loop'] else 'open'} loop, "
           + ("actuation instants (t_act) used" if inp["t_act_used"] else "no t_act: delays inferred from y and u")
           + ("; <b>truncated recording: diagnosed from what it holds</b>" if inp.get("truncated") else "")
           + "</p>"]

    names = [r["cause"] for r in report["causes"]]
    if names:
        out.append(f"<p class='cause named'>Cause{'s' if len(names) > 1 else ''}: {_e(' + '.join(names))}</p>")
    else:
        out.append("<p class='cause none'>Cause: none</p>"
                   "<p>The nominal model explains the data to within its noise"
                   + (", or what it misses is negligible (below)" if report["minor"] else "") + ".</p>")
    if names:
        out.append("<table><tr><th>cause</th><th>estimate [95 % interval]</th>"
                   "<th>held-out gain (fit points)</th></tr>")
        for r in report["causes"]:
            out.append(f"<tr><td>{_e(r['cause'])}</td><td>{_estimate_cells(r['estimate'], r['interval'])}</td>"
                       f"<td class=num>{_num(r['gain'], '+.2f')}</td></tr>")
        out.append("</table>")
        out.append(f"<p>Extended model: {_e(report['extended']['model'])}</p>")
    alt = report.get("alternative")
    if alt:
        out.append(f"<h2>As well explained by: {_e(' + '.join(alt['causes']))}</h2><p>{_e(alt['why'])}.</p>"
                   "<table><tr><th>cause</th><th>estimate [95 % interval]</th></tr>")
        for c in alt["causes"]:
            out.append(f"<tr><td>{_e(c)}</td><td>{_estimate_cells(alt['estimates'][c], alt['intervals'][c])}</td></tr>")
        out.append(f"</table><p>Held-out simulation fit {_num(alt['heldout_fit_pct'], '.2f')} %, BIC "
                   f"{_num(alt['delta_bic'], '+.1f')} against the named causes.</p>")
    if report["minor"]:
        out.append("<h2>Minor: detectable, not named</h2><table><tr><th>effect</th><th>estimate [95 % interval]"
                   "</th><th>delta BIC</th><th>held-out gain (points)</th><th>ISE change (%)</th><th>why not named"
                   "</th></tr>")
        for m in report["minor"]:
            out.append(f"<tr><td>{_e(m['cause'])}</td><td>{_estimate_cells(m['estimate'], m['interval'])}</td>"
                       f"<td class=num>{_num(m['delta_bic'], '.1f')}</td><td class=num>{_num(m['gain'], '+.3f')}</td>"
                       f"<td class=num>{_num(m['ise_change_pct'], '+.3g')}</td><td>{_e(m['why'])}</td></tr>")
        out.append("</table>")

    out.append("<h2>Gain</h2><table><tr><th>model</th><th>held-out simulation fit (%)</th>"
               "<th>one-step RMS</th></tr>")
    out.append(f"<tr><td>nominal</td><td class=num>{_num(g['nominal']['fit_pct'], '.2f')}</td>"
               f"<td class=num>{_num(g['nominal']['one_step_rms'])}</td></tr>")
    out.append(f"<tr><td>extended ({_e(' + '.join(names) or 'none')})</td>"
               f"<td class=num>{_num(g['extended']['fit_pct'], '.2f')}</td>"
               f"<td class=num>{_num(g['extended']['one_step_rms'])}</td></tr>")
    for c, o in (report["gain"].get("over_single") or {}).items():
        out.append(f"<tr><td>{_e(c)} alone</td><td class=num>{_num(o['single_heldout_fit_pct'], '.2f')}</td>"
                   f"<td class=small>the extended model gains {_num(o['fit_pct_gain'], '+.2f')} points over it"
                   "</td></tr>")
    out.append("</table>")
    out.append(f"<p class=small>{_e(g['method'])}; gain {_num(g['fit_pct_gain'], '+.2f')} fit points.</p>")
    entries = [r for r in report["causes"] + report["minor"] if (r.get("loop_ise") or {}).get("available")]
    if entries:
        out.append(f"<h2>What each cause does to the loop</h2><p class=small>"
                   f"{_e(report['loop_ise']['experiment'])}; {_e(report['loop_ise']['method'])}</p>"
                   "<table><tr><th>cause</th><th>added to the nominal loop: ISE change (%) [range]</th>"
                   "<th>removed from the explanation: ISE change (%) [range]</th></tr>")
        for r in entries:
            cells = []
            for name in ("adding", "removing"):
                d = r["loop_ise"][name]
                lo, hi = d["interval_pct"]
                cells.append(f"<td class=num>{_num(d['change_pct'], '+.3g')} [{_num(lo, '+.3g')}, "
                             f"{_num(hi, '+.3g')}]</td>")
            out.append(f"<tr><td>{_e(r['cause'])}</td>{''.join(cells)}</tr>")
        out.append("</table>")

    out.append("<h2>Figures</h2>")
    for name, fig in figures(report, arrays):
        out.append(f"<p><img alt='{_e(name)}' src='data:image/png;base64,{_png(fig)}'></p>")

    out.append("<h2>Ranking: each cause alone against the nominal model</h2><table><tr><th>cause</th>"
               "<th>delta BIC</th><th>fit (%)</th><th>held-out fit (%)</th><th>estimate [95 % interval]</th></tr>")
    for r in report["ranking"]:
        dbic = "structural" if r["structural"] else _num(r["delta_bic"], ".1f")
        out.append(f"<tr><td>{_e(r['cause'])}</td><td class=num>{dbic}</td><td class=num>{_num(r['fit_pct'], '.1f')}"
                   f"</td><td class=num>{_num(r.get('heldout_fit_pct'), '.1f')}</td>"
                   f"<td>{_estimate_cells(r['estimate'], r['interval'])}</td></tr>")
    for cause, why in report["excluded"].items():
        out.append(f"<tr><td>{_e(cause)}</td><td colspan=4>{_e(why)}</td></tr>")
    out.append("</table>")
    out.append(f"<p class=small>Selection: {_e(sig['rule'])} (margin {report['selection']['margin']:g}, "
               f"fit gain >= {sig['fit_gain_min_points']:g} point, ISE change >= {sig['ise_change_min_pct']:g} %, "
               f"quantization share >= {100 * sig['quantization_share_min']:g} %).</p>")
    if report["notes"] or report["extended"]["notes"]:
        out.append("<h2>Notes</h2><ul>" + "".join(f"<li>{_e(n)}</li>" for n in
                                                 report["notes"] + report["extended"]["notes"]) + "</ul>")
    out.append("</body></html>")
    return "\n".join(out)


def write_html(path: Path, report: dict, arrays: dict) -> str:
    from canloop.files import write_atomically

    import os

    text = render_html(report, arrays)
    write_atomically(path, lambda stream: stream.write(text))
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)  # a page to open and share, not a private temporary file
    return str(path)
