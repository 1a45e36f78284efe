"""The viewer page: one self-contained HTML file (Leaflet, styles, script and data inlined).

The page loads nothing at view time: Leaflet's minified JS and CSS come from the package
(``bsdpipe/view/vendor/leaflet``, vendored from the npm package ``leaflet``; its licence is
copied into the page), the map is drawn from the warehouse's own roads and buildings (no tile
server), and the data is a JSON block. ``window.bsdView`` exposes ``show(step)``, ``play()``,
``stop()`` and ``state()`` for scripting and tests.
"""

from __future__ import annotations

import html
import json
import re
from importlib import resources
from typing import Any

VENDOR = "vendor/leaflet"


def vendored(name: str) -> str:
    return resources.files("bsdpipe.view").joinpath(f"{VENDOR}/{name}").read_text("utf-8")


def _leaflet() -> tuple[str, str, str]:
    js = vendored("leaflet.js")
    js = re.sub(r"//# sourceMappingURL=\S+\s*$", "", js)  # no source map request
    css = vendored("leaflet.css")
    css = re.sub(r"url\(images/[^)]*\)", "none", css)  # marker/layer icons are not used
    return js, css, vendored("LICENSE")


STYLE = """
html, body { height: 100%; margin: 0; font: 13px/1.35 system-ui, sans-serif; }
#map { position: absolute; top: 0; bottom: 118px; left: 0; right: 0; background: #f4f3ef; }
#panel { position: absolute; left: 0; right: 0; bottom: 0; height: 118px; box-sizing: border-box;
  padding: 8px 12px; background: #fff; border-top: 1px solid #ccc; }
#controls { display: flex; align-items: center; gap: 10px; }
#bsd-step { flex: 1; }
#bsd-play { width: 72px; }
#bsd-label { min-width: 96px; font-weight: 600; }
#bsd-info { margin-top: 4px; white-space: nowrap; overflow: hidden; text-overflow: ellipsis; }
#bsd-status { margin-top: 3px; }
.lock { color: #1a9641; font-weight: 600; }
.wrong { color: #b2182b; font-weight: 600; }
#legend { position: absolute; top: 10px; right: 10px; z-index: 1000; background: rgba(255,255,255,.92);
  padding: 6px 9px; border: 1px solid #bbb; border-radius: 4px; }
#legend div { display: flex; align-items: center; gap: 6px; }
#legend i { display: inline-block; width: 12px; height: 12px; border-radius: 6px; border: 1px solid #333; }
#legend b.line { display: inline-block; width: 18px; height: 0; border-top: 3px solid; }
#title { position: absolute; top: 10px; left: 54px; z-index: 1000; background: rgba(255,255,255,.92);
  padding: 5px 9px; border: 1px solid #bbb; border-radius: 4px; font-weight: 600; }
"""

SCRIPT = r"""
(function () {
  const D = JSON.parse(document.getElementById('bsd-data').textContent);
  const W = D.steps.length;
  const P = i => [D.locations[i][1], D.locations[i][0]];
  const SW = ll => [ll[1], ll[0]];
  const COL = ['#d7191c', '#fd8d3c', '#fecc5c', '#bdbdbd'];
  const map = L.map('map', {zoomSnap: 0.25, preferCanvas: false});
  map.attributionControl.setPrefix('Leaflet');
  map.attributionControl.addAttribution(D.attribution.replace(/&/g, '&amp;').replace(/</g, '&lt;'));
  L.control.scale({imperial: false}).addTo(map);
  const buildings = L.polygon(D.buildings.map(r => [r.map(SW)]),
    {className: 'bsd-building', color: '#9e9a94', weight: 0.6, fillColor: '#d9d4cc',
     fillOpacity: 0.9, interactive: false}).addTo(map);
  const roads = L.polyline(D.roads.map(l => l.map(SW)),
    {className: 'bsd-road', color: '#6b6b6b', weight: 2, interactive: false}).addTo(map);
  L.polyline(D.true_route.map(P), {className: 'bsd-true-all', color: '#2c7bb6', weight: 3,
    opacity: 0.6, dashArray: '4 6', interactive: false}).addTo(map);
  const trueLine = L.polyline(D.true_route.map(P),
    {className: 'bsd-true', color: '#2c7bb6', weight: 7, opacity: 0.45}).addTo(map);
  const cand = L.layerGroup().addTo(map);
  const bestLine = L.polyline([], {className: 'bsd-best', color: '#7b3294', weight: 4,
    opacity: 0.9}).addTo(map);
  const here = L.circleMarker([0, 0], {className: 'bsd-here', radius: 7, color: '#08306b',
    weight: 2, fillColor: '#2c7bb6', fillOpacity: 1}).addTo(map);
  const est = L.circleMarker([0, 0], {className: 'bsd-estimate', radius: 6, color: '#40004b',
    weight: 2, fillColor: '#c2a5cf', fillOpacity: 1}).addTo(map);
  const lock = L.circleMarker([0, 0], {className: 'bsd-lock', radius: 13, color: '#1a9641',
    weight: 3, fill: false});
  const all = D.locations.length ? L.latLngBounds(D.true_route.map(P)) : null;
  const roadsB = roads.getBounds();
  const frame = D.frame ? L.latLngBounds(D.frame.map(P)) : null;  // a locate run: its track
  if (frame) {  // clear of the title (top left) and the legend (top right)
    map.fitBounds(frame, {paddingTopLeft: [20, 60], paddingBottomRight: [300, 20], maxZoom: 18});
  } else {
    map.fitBounds(roadsB.isValid() ? roadsB : all, {padding: [10, 10]});
  }

  const slider = document.getElementById('bsd-step');
  slider.max = String(W);
  const label = document.getElementById('bsd-label');
  const info = document.getElementById('bsd-info');
  const status = document.getElementById('bsd-status');
  const playBtn = document.getElementById('bsd-play');
  let cur = 1, timer = null, nCand = 0;

  function show(n) {
    n = Math.max(1, Math.min(W, Math.round(n)));
    cur = n;
    slider.value = String(n);
    const s = D.steps[n - 1];
    cand.clearLayers();
    nCand = 0;
    for (const c of s.candidates) {
      const e = Math.min(c[1], 3);
      L.circleMarker(P(c[0]), {className: 'bsd-cand bsd-cand-d' + e, radius: c[1] === 0 ? 5 : 4,
        color: '#333', weight: 0.6, fillColor: COL[e], fillOpacity: 0.95, interactive: false})
        .addTo(cand);
      nCand++;
    }
    bestLine.setLatLngs(s.best ? s.best.map(P) : []);
    trueLine.setLatLngs(D.true_route.slice(0, n).map(P));
    here.setLatLng(P(s.true_location));
    if (s.best_location !== null && s.best_location !== undefined) {
      est.setLatLng(P(s.best_location)); est.setStyle({opacity: 1, fillOpacity: 1});
    } else { est.setStyle({opacity: 0, fillOpacity: 0}); }
    const locked = D.localised_at !== null && n >= D.localised_at;
    const pos = locked && s.track_location !== null && n > D.localised_at ? s.track_location
      : s.best_location;
    if (locked && pos !== null) { lock.setLatLng(P(pos)).addTo(map); } else { lock.remove(); }
    here.bringToFront();
    label.textContent = 'step ' + n + ' / ' + W;
    const ham = s.hamming === null ? '-' : s.hamming;
    if (s.confidence !== undefined) {  // a locate run: the filter's own step
      info.textContent = 'observed BSD ' + s.est_bsd + '  ·  ' + s.phase + ', confidence '
        + s.confidence.toFixed(3) + ', within ' + Math.round(s.radius_m) + ' m  ·  '
        + s.candidate_routes + (s.candidate_routes === 1 ? ' candidate location' : ' candidate locations')
        + (s.error_m !== null && s.error_m !== undefined ? '  ·  error ' + s.error_m.toFixed(1) + ' m' : '');
    } else {
      info.textContent = 'observed BSD ' + s.est_bsd + ' (true ' + s.true_bsd + ')  ·  best route: '
        + 'Hamming ' + ham + ', ' + s.best_routes + (s.best_routes === 1 ? ' route' : ' routes')
        + ' at that distance, ends '
        + (s.correct ? 'at the true location' : 'elsewhere') + '  ·  ' + s.candidate_routes
        + (s.candidate_routes === 1 ? ' route' : ' routes') + ' within +' + D.delta + ' bits end at '
        + s.candidates.length + (s.candidates.length === 1 ? ' location' : ' locations');
    }
    if (D.localised_at === null) {
      status.innerHTML = 'criterion <b>' + D.criterion + '</b>: never localised on this route';
    } else if (locked) {
      status.innerHTML = '<span class="' + (D.correct ? 'lock' : 'wrong') + '">localised at step '
        + D.localised_at + (D.correct ? ' (correct)' : ' (wrong place)') + '</span>'
        + (n > D.localised_at ? ' · tracking' : '') + ' · criterion ' + D.criterion;
    } else {
      status.innerHTML = 'bootstrapping: not yet localised (criterion ' + D.criterion
        + ' holds at step ' + D.localised_at + ')';
    }
    document.body.dataset.step = String(n);
  }
  function stop() { if (timer) { clearInterval(timer); timer = null; } playBtn.textContent = '▶ play'; }
  function play() {
    if (timer) { stop(); return; }
    if (cur >= W) { show(1); }
    playBtn.textContent = '❚❚ pause';
    timer = setInterval(() => { if (cur >= W) { stop(); } else { show(cur + 1); } }, 700);
  }
  slider.addEventListener('input', () => { stop(); show(Number(slider.value)); });
  playBtn.addEventListener('click', play);
  document.addEventListener('keydown', ev => {
    if (ev.target === slider && ev.key !== ' ') { return; }  // the slider moves itself
    if (ev.key === 'ArrowRight') { stop(); show(cur + 1); }
    if (ev.key === 'ArrowLeft') { stop(); show(cur - 1); }
    if (ev.key === ' ') { ev.preventDefault(); play(); }
  });
  window.bsdView = {show, play, stop, data: D,
    state: () => ({step: cur, steps: W, candidates: nCand, best_points: bestLine.getLatLngs().length,
                   playing: timer !== null, locked: map.hasLayer(lock)})};
  show(1);
})();
"""


def render_page(data: dict[str, Any]) -> str:
    """The complete HTML document for ``data`` (from ``bsdpipe.view.data.view_data``)."""
    js, css, lic = _leaflet()
    payload = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    title = (f"{data['city']} {data['version']} · run {data['run']} · route {data['route']} · "
             f"{data['method']} ({data['setting']})")
    legend = "".join(
        f'<div><i style="background:{c}"></i>{t}</div>' for c, t in (
            ("#d7191c", "candidate end, best distance"), ("#fd8d3c", "+1 bit"),
            ("#fecc5c", "+2 bits"))) + (
        '<div><b class="line" style="border-color:#7b3294"></b>best route</div>'
        '<div><b class="line" style="border-color:#8fb5d9"></b>true route so far (dashed: to come)</div>'
        '<div><i style="background:#2c7bb6"></i>true position</div>'
        '<div><i style="background:#c2a5cf"></i>estimate</div>'
        '<div><i style="background:#fff;border:3px solid #1a9641"></i>localised</div>')
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>bsdpipe view: {html.escape(title)}</title>
<!-- Leaflet 1.9.4, https://leafletjs.com, licence:
{html.escape(lic)}
-->
<style>{css}</style>
<style>{STYLE}</style>
</head>
<body>
<div id="map"></div>
<div id="title">{html.escape(title)}</div>
<div id="legend">{legend}</div>
<div id="panel">
  <div id="controls">
    <button id="bsd-play" type="button">▶ play</button>
    <span id="bsd-label">step 1</span>
    <input id="bsd-step" type="range" min="1" max="1" value="1" step="1"
           aria-label="localisation step">
  </div>
  <div id="bsd-info"></div>
  <div id="bsd-status"></div>
  <div style="color:#666;margin-top:3px">{html.escape(data['attribution'])}</div>
</div>
<script type="application/json" id="bsd-data">{payload}</script>
<script>{js}</script>
<script>{SCRIPT}</script>
</body>
</html>
"""
