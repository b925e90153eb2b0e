"""The map page of `helios serve` (``GET /map``): every robot's places, the queries' candidates.

One static HTML file with inline JavaScript and SVG, no outside scripts: it reads the token from
the URL fragment (``/map#token=...``: a fragment never reaches the server's logs), fetches
``/v1/map`` every 2 s and draws each sequence's places as a trajectory (one colour per robot),
and for the latest queries made with a pose an edge to each candidate: solid for a verified
closure (fitness >= 0.4), dashed for the other candidates.
"""

MAP_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>helios-lpr: one place map</title>
<style>
body { margin: 0; font: 13px sans-serif; background: #fafafa; }
#legend { position: absolute; top: 8px; left: 8px; background: #ffffffe0; padding: 6px 10px;
          border: 1px solid #ccc; border-radius: 4px; }
svg { width: 100vw; height: 100vh; display: block; }
</style></head>
<body><svg id="map" xmlns="http://www.w3.org/2000/svg"></svg><div id="legend">loading</div>
<script>
const NS = "http://www.w3.org/2000/svg";
const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2",
                "#17becf"];
const token = new URLSearchParams(location.hash.slice(1)).get("token") || "";

function el(name, attrs, parent) {
  const node = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  parent.appendChild(node);
  return node;
}

function draw(data) {
  const svg = document.getElementById("map");
  svg.replaceChildren();
  const xs = data.places.map(p => p.x).concat(data.queries.map(q => q.x));
  const ys = data.places.map(p => p.y).concat(data.queries.map(q => q.y));
  if (!xs.length) {
    document.getElementById("legend").textContent = "no places with a pose";
    return;
  }
  const pad = 10, x0 = Math.min(...xs) - pad, x1 = Math.max(...xs) + pad;
  const y0 = Math.min(...ys) - pad, y1 = Math.max(...ys) + pad;
  svg.setAttribute("viewBox", `${x0} ${-y1} ${x1 - x0} ${y1 - y0}`);  // y up: drawn at -y
  const u = Math.max(x1 - x0, y1 - y0) / 400;  // marker sizes follow the map's extent
  const robots = [...new Set(data.places.map(p => p.robot))].sort();
  const color = r => COLORS[robots.indexOf(r) % COLORS.length];
  const byId = new Map(data.places.map(p => [p.id, p]));
  const edges = el("g", {id: "edges"}, svg);
  for (const q of data.queries) {
    for (const c of q.candidates) {
      const p = byId.get(c.id);
      if (!p) continue;
      const kind = c.score !== null && c.score >= 0.4 ? "closure" : "candidate";
      const style = kind === "closure"
        ? {stroke: "#000", "stroke-width": 1.2 * u}
        : {stroke: "#888", "stroke-width": 0.6 * u, "stroke-dasharray": `${3 * u} ${2 * u}`};
      el("line", {class: kind, x1: q.x, y1: -q.y, x2: p.x, y2: -p.y, ...style}, edges);
    }
  }
  const sequences = new Map();
  for (const p of data.places) {
    if (!sequences.has(p.sequence)) sequences.set(p.sequence, []);
    sequences.get(p.sequence).push(p);
  }
  for (const [name, ps] of sequences) {
    ps.sort((a, b) => a.stamp_s - b.stamp_s);
    const g = el("g", {class: "sequence", "data-sequence": name}, svg);
    el("polyline", {points: ps.map(p => `${p.x},${-p.y}`).join(" "), fill: "none",
                    stroke: color(ps[0].robot), "stroke-width": u, opacity: 0.6}, g);
    for (const p of ps) el("circle", {class: "place", cx: p.x, cy: -p.y, r: 2.5 * u,
                                      fill: color(p.robot)}, g);
  }
  for (const q of data.queries) {
    el("circle", {class: "query", cx: q.x, cy: -q.y, r: 4 * u, fill: "none", stroke: "#000",
                  "stroke-width": 0.8 * u}, svg);
  }
  const legend = document.getElementById("legend");
  legend.replaceChildren();
  const title = document.createElement("div");
  title.textContent = `${data.places.length} places, ${data.queries.length} recent queries`;
  legend.appendChild(title);
  for (const r of robots) {
    const row = document.createElement("div");
    const sensors = [...new Set(data.places.filter(p => p.robot === r).map(p => p.sensor))];
    row.innerHTML = `<span style="color:${color(r)}">&#9679;</span> `;
    row.appendChild(document.createTextNode(`${r || "(no robot)"} (${sensors.join(", ")})`));
    legend.appendChild(row);
  }
}

async function refresh() {
  try {
    const response = await fetch("/v1/map", {headers: {Authorization: "Bearer " + token}});
    if (!response.ok) {
      document.getElementById("legend").textContent = `error ${response.status}: add #token=...`;
      return;
    }
    draw(await response.json());
  } catch (err) {
    document.getElementById("legend").textContent = "service unreachable";
  }
}
refresh();
setInterval(refresh, 2000);
</script></body></html>
"""
