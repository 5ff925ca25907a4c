// mbc-gcs browser view: a live flight (snapshots over a WebSocket) or a recorded one (the
// timeline, played here). Draws with plotly.js (served from the plotly Python package);
// window.mbcState always holds the snapshot on screen.
"use strict";
(() => {
  const CFG = window.MBC_CONFIG || {};
  const Q = CFG.token ? "?token=" + encodeURIComponent(CFG.token) : "";
  const COLOUR = {
    offboard: "#2e7d32", airborne: "#0277bd", armed: "#0277bd", healthy: "#607d8b", discovered: "#9e9e9e",
    unknown: "#bdbdbd", landing: "#ef6c00", landed: "#6d4c41", failsafe: "#c62828", lost: "#c62828",
  };
  const TRAIL = 40;           // points of each vehicle's trail
  const DRAW_MS = 100;        // the page redraws at most 10 times a second
  const RATIO_TICKS = [0.9, 0.95, 0.98, 0.99, 1, 1.01, 1.02, 1.05, 1.1, 1.2, 1.5, 2, 3, 5, 10, 20, 50, 100, 200, 500, 1000, 1e4, 1e5];
  const LABELS_MAX = 25;      // more vehicles: no id labels on the plots (hover shows them; labels are costly to draw)
  const $ = (id) => document.getElementById(id);
  let scene = null;
  let latest = null;
  let dirty = false;
  const trails = new Map();   // live: id -> [[x, y, z], ...]
  const rows = new Map();     // id -> <tr>
  window.mbcState = null;
  // snapshots received and drawn, the time spent drawing [ms] in all and per part
  window.mbcCounts = { received: 0, drawn: 0, drawMs: 0, partMs: { scene3d: 0, topview: 0, jchart: 0, table: 0 }, partN: { scene3d: 0, topview: 0, jchart: 0, table: 0 } };
  const timed = (part, f) => {
    const t0 = performance.now();
    f();
    window.mbcCounts.partMs[part] += performance.now() - t0;
    window.mbcCounts.partN[part] += 1;
  };

  const fmt = (x, d) => (x === null || x === undefined || !Number.isFinite(x)) ? "-" : Number(x).toFixed(d);

  async function getJSON(path) {
    const r = await fetch(path + Q, { cache: "no-store" });
    if (!r.ok) throw new Error(path + ": HTTP " + r.status);
    return r.json();
  }

  // -- the scene's static part -------------------------------------------------------------
  function boxEdges(b) {
    const [x0, y0, z0] = b.min, [x1, y1, z1] = b.max;
    const c = [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]];
    const e = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]];
    const x = [], y = [], z = [];
    for (const [a, b2] of e) { x.push(c[a][0], c[b2][0], null); y.push(c[a][1], c[b2][1], null); z.push(c[a][2], c[b2][2], null); }
    return { x, y, z };
  }
  function boxMesh(b, colour, opacity, name) {
    const [x0, y0, z0] = b.min, [x1, y1, z1] = b.max;
    return {
      type: "mesh3d", name, showlegend: false, hoverinfo: "name", color: colour, opacity, flatshading: true,
      x: [x0, x1, x1, x0, x0, x1, x1, x0], y: [y0, y0, y1, y1, y0, y0, y1, y1], z: [z0, z0, z0, z0, z1, z1, z1, z1],
      i: [0, 0, 4, 4, 0, 0, 3, 3, 0, 0, 1, 1], j: [1, 2, 5, 6, 1, 5, 2, 6, 3, 7, 2, 6], k: [2, 3, 6, 7, 5, 4, 6, 7, 7, 4, 6, 5],
    };
  }
  function static3d() {
    const d = boxEdges(scene.domain), g = boxEdges(scene.geofence);
    const out = [
      { type: "scatter3d", mode: "lines", name: "domain", x: d.x, y: d.y, z: d.z, line: { color: "#9e9e9e", width: 2 }, hoverinfo: "skip" },
      { type: "scatter3d", mode: "lines", name: "geofence", x: g.x, y: g.y, z: g.z, line: { color: "#e57373", width: 2, dash: "dash" }, hoverinfo: "skip" },
    ];
    scene.obstacles.forEach((o, k) => out.push(boxMesh(o, "#8d6e63", 0.55, o.name || "obstacle " + (k + 1))));
    scene.density.forEach((b, k) => out.push(boxMesh(
      { min: [b.min[0], b.min[1], scene.domain.min[2]], max: [b.max[0], b.max[1], scene.domain.min[2] + 0.2] },
      "#fdd835", 0.35, (b.name || "density box " + (k + 1)) + " (weight " + b.weight + ")")));
    return out;
  }
  function rect(b, line, fill, dash) {
    return { type: "rect", x0: b.min[0], y0: b.min[1], x1: b.max[0], y1: b.max[1], line: { color: line, width: 1.5, dash: dash || "solid" },
             fillcolor: fill, layer: "below" };
  }

  // -- Voronoi cells of the active agents, clipped to the domain (half-plane clipping) --------
  function clip(poly, nx, ny, c) {   // keep the part with nx*x + ny*y <= c
    const out = [];
    for (let i = 0; i < poly.length; i++) {
      const p = poly[i], q = poly[(i + 1) % poly.length];
      const dp = nx * p[0] + ny * p[1] - c, dq = nx * q[0] + ny * q[1] - c;
      if (dp <= 0) out.push(p);
      if ((dp <= 0) !== (dq <= 0)) { const t = dp / (dp - dq); out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]); }
    }
    return out;
  }
  function cells(pts, box) {
    return pts.map((p, i) => {
      let poly = [[box.min[0], box.min[1]], [box.max[0], box.min[1]], [box.max[0], box.max[1]], [box.min[0], box.max[1]]];
      for (let j = 0; j < pts.length && poly.length; j++) {
        if (j === i) continue;
        const q = pts[j], nx = q[0] - p[0], ny = q[1] - p[1];
        if (nx === 0 && ny === 0) continue;
        poly = clip(poly, nx, ny, (nx * (p[0] + q[0]) + ny * (p[1] + q[1])) / 2);
      }
      return poly;
    });
  }

  // -- drawing -----------------------------------------------------------------------------
  function colourOf(v) { return v.active === false && v.state === "offboard" ? "#9e9e9e" : (COLOUR[v.state] || "#455a64"); }

  function draw3d(s) {
    const vs = s.vehicles.filter((v) => v.pos_enu);
    const tg = vs.filter((v) => v.target_enu);
    const trailXYZ = [[], [], []], stepXYZ = [[], [], []];
    for (const v of vs) {
      for (const p of (v.trail || [])) { trailXYZ[0].push(p[0]); trailXYZ[1].push(p[1]); trailXYZ[2].push(p[2]); }
      trailXYZ[0].push(null); trailXYZ[1].push(null); trailXYZ[2].push(null);
    }
    for (const v of tg) {
      for (let a = 0; a < 3; a++) stepXYZ[a].push(v.pos_enu[a], v.target_enu[a], null);
    }
    const ids = vs.map((v) => String(v.id));
    const dyn3d = [
      { type: "scatter3d", mode: "lines", name: "trail", x: trailXYZ[0], y: trailXYZ[1], z: trailXYZ[2], line: { color: "#90caf9", width: 3 }, hoverinfo: "skip" },
      { type: "scatter3d", mode: "lines", name: "step", x: stepXYZ[0], y: stepXYZ[1], z: stepXYZ[2], line: { color: "#ff7043", width: 4 }, hoverinfo: "skip" },
      { type: "scatter3d", mode: "markers", name: "target", x: tg.map((v) => v.target_enu[0]), y: tg.map((v) => v.target_enu[1]),
        z: tg.map((v) => v.target_enu[2]), marker: { symbol: "diamond-open", size: 4, color: "#ff7043" }, text: tg.map((v) => "target " + v.id), hoverinfo: "text" },
      { type: "scatter3d", mode: vs.length <= LABELS_MAX ? "markers+text" : "markers", name: "vehicles", x: vs.map((v) => v.pos_enu[0]), y: vs.map((v) => v.pos_enu[1]),
        z: vs.map((v) => v.pos_enu[2]), text: ids, textposition: "top center", marker: { size: 5, color: vs.map(colourOf) },
        hovertext: vs.map((v) => "vehicle " + v.id + ": " + v.state), hoverinfo: "text" },
    ];
    Plotly.react("scene3d", static3d().concat(dyn3d), {
      uirevision: "keep", margin: { l: 0, r: 0, t: 24, b: 0 }, title: { text: "3D (ENU, true scale)", font: { size: 12 } },
      showlegend: true, legend: { x: 0, y: 1, font: { size: 10 } },
      scene: { aspectmode: "data", xaxis: { title: { text: "east [m]" } }, yaxis: { title: { text: "north [m]" } }, zaxis: { title: { text: "up [m]" } } },
    }, { displaylogo: false, responsive: true });
  }

  function drawTop(s) {
    const vs = s.vehicles.filter((v) => v.pos_enu);
    const tg = vs.filter((v) => v.target_enu);
    const ids = vs.map((v) => String(v.id));
    const act = vs.filter((v) => v.active !== false);
    const polys = cells(act.map((v) => [v.pos_enu[0], v.pos_enu[1]]), scene.domain);
    const cx = [], cy = [];
    for (const p of polys) { if (!p.length) continue; for (const q of p.concat([p[0]])) { cx.push(q[0]); cy.push(q[1]); } cx.push(null); cy.push(null); }
    const shapes = [rect(scene.domain, "#9e9e9e", "rgba(0,0,0,0)"), rect(scene.geofence, "#e57373", "rgba(0,0,0,0)", "dash")];
    scene.density.forEach((b) => shapes.push(rect(b, "#fbc02d", "rgba(253,216,53,0.25)")));
    scene.obstacles.forEach((o) => shapes.push(rect(o, "#6d4c41", "rgba(141,110,99,0.6)")));
    Plotly.react("topview", [
      { type: "scatter", mode: "lines", name: "Voronoi cells", x: cx, y: cy, line: { color: "#5c6bc0", width: 1 }, hoverinfo: "skip" },
      { type: "scatter", mode: "markers", name: "targets", x: tg.map((v) => v.target_enu[0]), y: tg.map((v) => v.target_enu[1]),
        marker: { symbol: "diamond-open", size: 7, color: "#ff7043" }, hoverinfo: "skip" },
      { type: "scatter", mode: vs.length <= LABELS_MAX ? "markers+text" : "markers", name: "vehicles", x: vs.map((v) => v.pos_enu[0]), y: vs.map((v) => v.pos_enu[1]),
        text: ids, textposition: "top right", marker: { size: 8, color: vs.map(colourOf) }, hoverinfo: "text",
        hovertext: vs.map((v) => "vehicle " + v.id + ": " + v.state) },
    ], {
      uirevision: "keep", shapes, margin: { l: 45, r: 10, t: 24, b: 35 }, title: { text: "top view: Voronoi cells of the active agents", font: { size: 12 } },
      showlegend: false, xaxis: { title: { text: "east [m]" }, range: [scene.domain.min[0], scene.domain.max[0]], constrain: "domain" },
      yaxis: { title: { text: "north [m]" }, range: [scene.domain.min[1], scene.domain.max[1]], scaleanchor: "x", scaleratio: 1 },
    }, { displaylogo: false, responsive: true });
  }

  function drawJ(s) {
    const js = s.j_series || [], stride = s.j_series_stride || 1, n = js.length;
    const its = js.map((_, k) => (k === n - 1 ? (s.iteration || n) - 1 : k * stride));
    // one J curve on a log axis; the right axis reads the same curve as J/J_opt, the dashed line is J_opt
    const jchart = [{ type: "scatter", mode: "lines", name: "J [m\u00b2]", x: its, y: js, line: { color: "#1565c0" } }];
    const finite = js.filter((j) => j > 0);
    const lay = {
      uirevision: "keep", margin: { l: 55, r: 60, t: 24, b: 35 }, title: { text: "J and J/J_opt over iterations", font: { size: 12 } },
      legend: { x: 0.55, y: 1, font: { size: 10 } }, xaxis: { title: { text: "iteration" }, range: [0, Math.max(1, s.total || n)] },
      yaxis: { title: { text: "J [m\u00b2]" }, type: "log" },
    };
    if (s.j_opt && finite.length) {
      const lo = Math.log10(Math.min(s.j_opt, ...finite) / 1.05), hi = Math.log10(Math.max(s.j_opt * 1.2, ...finite) * 1.1);
      const l2 = Math.log10(s.j_opt);
      lay.yaxis.range = [lo, hi];
      lay.yaxis.autorange = false;
      const r0 = Math.pow(10, lo - l2), r1 = Math.pow(10, hi - l2);
      const gap = (hi - lo) / 10;   // ticks at least a tenth of the axis apart (log units), 1 always among them
      const ticks = [];
      for (const r of RATIO_TICKS.filter((q) => q >= r0 && q <= r1)) {
        const l = Math.log10(r);
        if (r === 1) { while (ticks.length && l - Math.log10(ticks[ticks.length - 1]) < gap) ticks.pop(); ticks.push(r); }
        else if (!ticks.length || l - Math.log10(ticks[ticks.length - 1]) >= gap) ticks.push(r);
      }
      lay.yaxis2 = { title: { text: "J/J_opt" }, type: "log", overlaying: "y", side: "right", showgrid: false, range: [lo - l2, hi - l2], autorange: false,
                     tickvals: ticks, ticktext: ticks.map((r) => String(r)) };
      jchart.push({ type: "scatter", mode: "lines", name: "J_opt", x: [0, Math.max(1, s.total || n)], y: [s.j_opt, s.j_opt],
                    line: { color: "#2e7d32", dash: "dash", width: 1.5 }, hoverinfo: "skip" });
      jchart.push({ type: "scatter", mode: "lines", name: "J/J_opt", x: its, y: js.map((j) => j / s.j_opt), yaxis: "y2",
                    line: { width: 0 }, showlegend: false, hovertemplate: "J/J_opt %{y:.4f}<extra></extra>" });
    }
    Plotly.react("jchart", jchart, lay, { displaylogo: false, responsive: true });
  }

  let jKey = "";  // the J chart changes once per iteration: redrawn only then
  function draw(s) {
    timed("scene3d", () => draw3d(s));
    timed("topview", () => drawTop(s));
    const key = [s.iteration, (s.j_series || []).length, s.j_series_stride, s.total, s.j_opt].join(",");
    if (key !== jKey) { jKey = key; timed("jchart", () => drawJ(s)); }
    timed("table", () => drawTable(s));
    $("iteration").textContent = (s.iteration ?? "-") + (s.total ? " / " + s.total : "");
    $("jvalue").textContent = fmt(s.j, 1);
    $("jratio").textContent = fmt(s.j_ratio, 4);
    $("minsep").textContent = fmt(s.min_separation_m, 1);
    $("phase").textContent = (s.phase || s.kind) + (s.mode === "broadcast" ? " (broadcast mode)" : "");
    const ev = $("events");
    ev.replaceChildren(...(s.events || []).filter((e) => e.event !== "state").slice(-5).map((e) => {
      const li = document.createElement("li");
      li.textContent = fmt(e.t, 1) + " s  " + e.event + "  " + Object.entries(e).filter(([k]) => k !== "t" && k !== "event").map(([k, v]) => k + "=" + JSON.stringify(v)).join(" ");
      return li;
    }));
  }

  function drawTable(s) {
    const body = document.querySelector("#vehicles tbody");
    for (const v of s.vehicles) {
      let tr = rows.get(v.id);
      if (!tr) {
        tr = document.createElement("tr");
        tr.dataset.vehicleId = String(v.id);
        for (let k = 0; k < 7; k++) tr.appendChild(document.createElement("td"));
        body.appendChild(tr);
        rows.set(v.id, tr);
      }
      tr.dataset.state = v.state || "unknown";
      tr.classList.toggle("inactive", v.active === false);
      const c = tr.children;
      c[0].textContent = String(v.id);
      c[1].textContent = (v.state || "-") + (v.waiting ? ": waiting for " + v.waiting : "") + (v.lagging ? " (lagging)" : "");
      c[2].textContent = v.mode || "-";
      c[3].textContent = v.battery_pct === null || v.battery_pct === undefined ? "-" : fmt(v.battery_pct, 0) + " %";
      c[4].textContent = fmt(v.link_age_s, 1);
      c[4].classList.toggle("bad", v.link_age_s > 1.0);
      c[5].textContent = fmt(v.tracking_m, 2);
      c[6].textContent = String(v.rejected || 0);
      c[6].classList.toggle("bad", (v.rejected || 0) > 0);
    }
  }

  function show(s) {   // the newest snapshot; drawn at the next tick (at most every DRAW_MS, and idle at least as long as a draw took)
    latest = s;
    dirty = true;
  }
  let calm = 0;  // no draw before this time: a slow machine spends about half its time drawing, not all of it
  setInterval(() => {
    if (dirty && latest && scene && performance.now() >= calm) {
      dirty = false;
      window.mbcState = latest;
      const t0 = performance.now();
      draw(latest);
      const t1 = performance.now();
      // idle as long as the draw took (at most 400 ms; the first draw, which sets plotly up, not counted)
      calm = window.mbcCounts.drawn === 0 ? 0 : Math.max(t0 + DRAW_MS - 5, t1 + Math.min(t1 - t0, 400));
      window.mbcCounts.drawn += 1;
      window.mbcCounts.drawMs += t1 - t0;
    }
  }, DRAW_MS / 2);

  // -- live: snapshots over the WebSocket ----------------------------------------------------
  function live() {
    let wait = 250;
    const connect = () => {
      const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws" + Q);
      ws.onopen = () => { wait = 250; $("link").textContent = "live"; };
      ws.onmessage = (ev) => {
        const s = JSON.parse(ev.data);
        window.mbcCounts.received += 1;
        for (const v of s.vehicles) {
          if (!v.pos_enu) continue;
          const t = trails.get(v.id) || [];
          const last = t[t.length - 1];
          if (!last || last[0] !== v.pos_enu[0] || last[1] !== v.pos_enu[1] || last[2] !== v.pos_enu[2]) t.push(v.pos_enu);
          if (t.length > TRAIL) t.shift();
          trails.set(v.id, t);
          v.trail = t.slice();
        }
        show(s);
      };
      ws.onclose = () => {
        $("link").textContent = latest && latest.phase === "done" ? "flight ended" : "disconnected, retrying";
        setTimeout(connect, wait);
        wait = Math.min(wait * 2, 5000);
      };
    };
    connect();
    if (CFG.control_token) {
      const b = $("landall");
      b.hidden = false;
      b.onclick = async () => {
        if (!window.confirm("Land every vehicle now? This ends the mission, as Ctrl-C does.")) return;
        b.disabled = true;
        try {
          const r = await fetch("/api/land-all" + Q, { method: "POST", headers: { "X-MBC-Control": CFG.control_token } });
          const out = await r.json().catch(() => ({ text: "HTTP " + r.status }));
          $("link").textContent = out.text || "land-all sent";
        } catch (e) { b.disabled = false; $("link").textContent = "land-all failed: " + e; }
      };
    }
  }

  // -- replay: the recorded frames, played here ------------------------------------------------
  function replay(tl) {
    const F = tl.frames, ids = tl.ids;
    if (!F.length) { $("phase").textContent = "this log has no iteration"; return; }
    // each frame's time, strictly increasing (a log may hold several iterations at one time)
    const T = [];
    F.forEach((f, k) => T.push(k ? Math.max(f.t, T[k - 1] + 1e-3) : f.t));
    const t0 = T[0], t1 = tl.final && tl.final.t > T[T.length - 1] ? tl.final.t : T[T.length - 1];
    const player = $("player"), slider = $("slider"), button = $("play"), speed = $("speed");
    player.hidden = false;
    let t = t0, playing = false, wall = 0;
    const frameAt = (tt) => { let lo = 0, hi = F.length - 1; while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (T[mid] <= tt) lo = mid; else hi = mid - 1; } return lo; };
    const stateAt = (id, tt) => { let st = "unknown"; for (const [ts, s] of (tl.states[String(id)] || [])) { if (ts <= tt) st = s; else break; } return st; };
    const lerp = (p, q, a) => [p[0] + a * (q[0] - p[0]), p[1] + a * (q[1] - p[1]), p[2] + a * (q[2] - p[2])];
    const dist = (p, q) => Math.hypot(p[0] - q[0], p[1] - q[1], p[2] - q[2]);
    function at(tt) {
      const k = frameAt(tt), f = F[k], nxt = k + 1 < F.length ? F[k + 1] : tl.final;
      const ft = T[k], nt = k + 1 < F.length ? T[k + 1] : (tl.final ? tl.final.t : ft);
      const a = nxt && nt > ft ? Math.min(1, Math.max(0, (tt - ft) / (nt - ft))) : 0;
      const prev = k > 0 ? F[k - 1] : null;
      const vehicles = ids.map((id, n) => {
        const pos = nxt ? lerp(f.measured_enu[n], nxt.measured_enu[n], a) : f.measured_enu[n];
        const trail = F.slice(Math.max(0, k - TRAIL + 1), k + 1).map((g) => g.measured_enu[n]).concat([pos]);
        return { id, state: stateAt(id, tt), mode: null, active: f.active.includes(id), pos_enu: pos, target_enu: f.commanded_enu[n],
                 tracking_m: prev ? dist(f.measured_enu[n], prev.commanded_enu[n]) : null, battery_pct: null, link_age_s: null,
                 rejected: tl.rejected[String(id)] || 0, trail };
      });
      const act = vehicles.filter((v) => v.active);
      let minsep = null;
      for (let i = 0; i < act.length; i++) for (let j = i + 1; j < act.length; j++) {
        const d = dist(act[i].pos_enu, act[j].pos_enu); if (minsep === null || d < minsep) minsep = d;
      }
      return { kind: "replay", phase: "replay", mode: tl.mode, mission: tl.mission, t: tt, iteration: f.iteration + 1, total: tl.total,
               j: f.j, j_opt: tl.j_opt, j_ratio: tl.j_opt ? f.j / tl.j_opt : null, min_separation_m: minsep,
               j_series: F.slice(0, k + 1).map((g) => g.j), j_series_stride: 1, vehicles, events: [] };
    }
    const setT = (tt, moveSlider) => {
      t = Math.min(t1, Math.max(t0, tt));
      if (moveSlider) slider.value = String(Math.round(1000 * (t - t0) / Math.max(1e-9, t1 - t0)));
      $("clock").textContent = "t " + fmt(t, 1) + " s of " + fmt(t1, 1) + " s" + (tl.end ? "  (" + tl.end + ")" : "");
      show(at(t));
    };
    slider.addEventListener("input", () => { setT(t0 + (t1 - t0) * Number(slider.value) / 1000, false); });
    button.onclick = () => {
      playing = !playing;
      if (playing && t >= t1) setT(t0, true);
      button.textContent = playing ? "Pause" : "Play";
      wall = performance.now();
    };
    const tick = (now) => {
      if (playing) {
        setT(t + (now - wall) / 1000 * Number(speed.value), true);
        if (t >= t1) { playing = false; button.textContent = "Play"; }
      }
      wall = now;
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
    $("link").textContent = "replay of a recorded flight";
    setT(t0, true);
  }

  async function main() {
    try {
      scene = await getJSON("/api/scene");
      if (scene.kind === "replay") replay(await getJSON("/api/timeline"));
      else live();
    } catch (e) {
      $("phase").textContent = "error: " + e.message;
    }
  }
  main();
})();
