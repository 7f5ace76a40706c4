// pivotd status page: renders /api/status snapshots pushed over server-sent events.
// No framework, no build step; everything comes from the daemon itself.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  // red: a fault (Aborted needs Clear); amber: stopped or held on purpose, nothing wrong
  const BAD_STATES = new Set(["Aborting", "Aborted"]);
  const WAIT_STATES = new Set(["Stopping", "Stopped", "Held", "Holding"]);
  let imageKey = null;
  const driftTools = new Set();

  function text(id, value) { const el = $(id); if (el) el.textContent = value; }
  function mm(v, digits) { return (v === null || v === undefined) ? "n/a" : Number(v).toFixed(digits === undefined ? 4 : digits); }
  function triple(t, digits) { return (t && t.length === 3) ? t.map((v) => mm(v, digits)).join(" / ") : "n/a"; }
  function utc(t) { return t ? new Date(t * 1000).toISOString().replace("T", " ").slice(0, 19) : "-"; }
  function health(id, ok) { const el = $(id); el.textContent = ok ? "ok" : "NOT OK"; el.className = "health " + (ok ? "ok" : "bad"); }

  function renderState(s) {
    const name = s.state.name;
    text("state", name);
    document.querySelectorAll("#state-diagram .st").forEach((g) => {
      const active = g.id === "st-" + name;
      g.classList.toggle("active", active);
      g.classList.toggle("bad", active && BAD_STATES.has(name));
      g.classList.toggle("wait", active && WAIT_STATES.has(name));
    });
    $("simulated").hidden = !s.simulated;
    const e = s.error;
    text("error-code", String(e.code));
    text("error-name", e.code ? e.name : "");
    text("error-message", e.message ? e.message : "");
    text("error-meaning", e.code && e.message ? "(" + e.meaning + ")" : e.meaning);
    $("error").classList.toggle("bad", e.code !== 0);
  }

  function renderJob(s) {
    const j = s.job;
    const running = j.active || j.job_id;
    text("job-name", running ? (j.job || ("job " + j.job_id)) + (j.active ? "" : " (ended)") : "-");
    text("job-tool", j.tool_id ? String(j.tool_id) : "-");
    $("job-progress").value = j.progress_percent;
    text("job-percent", j.progress_percent + " %");
    text("job-pose", j.pose_index ? (j.pose_index + (j.pose_count ? " of " + j.pose_count : "")) : "-");
    text("job-iteration", j.iteration === null || j.iteration === undefined ? "-" : String(j.iteration));
    text("job-residual", j.residual_mm ? triple(j.residual_mm.map((v) => v === null ? null : v * 1000), 2) + " \u00b5m" : "-");
    text("job-message", j.message || "-");
  }

  function renderHealth(s) {
    const h = s.health;
    health("h-robot", h.robot);
    health("h-camera-x", h.camera_x);
    health("h-camera-y", h.camera_y);
    text("h-plc", h.plc_clients === null ? "n/a" : String(h.plc_clients) + (s.plc.address ? " on " + s.plc.address : ""));
    const u = s.opcua;
    text("h-opcua", !u ? "off" : !u.running ? "server process restarting (" + u.restarts + " restarts)" : u.sessions + " sessions on " + u.url + ", " + u.calls + " calls (" + u.refused_calls + " refused)" + (u.restarts ? ", " + u.restarts + " restarts" : ""));
    const w = h.watchdog;
    const el = $("h-watchdog");
    if (!w.enabled) { el.textContent = "off"; el.className = ""; }
    else { el.textContent = (w.tripped ? "TRIPPED" : "ok") + " (" + w.timeout_s + " s, " + w.trips + " trips)"; el.className = w.tripped ? "bad" : "ok"; }
    const d = s.disk;
    const disk = $("h-disk");
    if (!d) { disk.textContent = "n/a"; disk.className = ""; text("h-reports", "n/a"); return; }
    const mb = (b) => b === null || b === undefined ? "?" : (b / 1e6).toFixed(0) + " MB";
    disk.textContent = (d.disk_low ? "DISK LOW: " : "ok: ") + mb(d.free_bytes) + " free (floor " + mb(d.min_free_bytes) + ")";
    disk.className = d.disk_low ? "bad" : "ok";
    text("h-reports", d.reports + " folders, " + mb(d.reports_bytes) + (d.keep.total_bytes ? " of " + mb(d.keep.total_bytes) : "") + ", " + d.deleted_total + " deleted since start");
  }

  function renderImage(s) {
    const im = s.image;
    if (!im) return;
    const label = im.name + (im.source === "report" ? " (report " + im.report + ")" : (im.running ? " (running job)" : " (last job)"));
    text("image-name", label);
    if (im.key === imageKey) return;
    imageKey = im.key;
    $("img-x").src = im.x;
    $("img-y").src = im.y;
    $("img-x").alt = "x camera: " + im.name;
    $("img-y").alt = "y camera: " + im.name;
  }

  function renderResults(s) {
    const body = document.querySelector("#results tbody");
    const rows = [];
    for (const t of s.tools) {
      const r = t.last;
      const tr = document.createElement("tr");
      tr.id = "result-tool-" + t.tool_id;
      const cells = [String(t.tool_id)];
      if (r) {
        cells.push(r.job, r.ok ? "ok" : ("error " + r.code + (r.error ? " " + r.error.name : "")),
          triple(r.tcp_mm), triple(r.tcp_sigma_mm), mm(r.tcp_u95_mm), mm(r.rms_mm), utc(r.time), r.report || "-");
      } else {
        cells.push("-", "no result yet", "n/a", "n/a", "n/a", "n/a", "-", "-");
      }
      cells.push(t.last_good ? triple(t.last_good.tcp_mm) : "n/a");
      const h = r && r.health;
      cells.push(!h ? "n/a" : (h.in_spec === false ? "OUT (" + h.code + "): " + h.message
        : (h.in_spec ? "in spec" : "figures only")));
      cells.forEach((c, i) => {
        const td = document.createElement("td");
        if (i === 8 && r && r.report) {
          const a = document.createElement("a");
          a.href = "/api/reports/" + encodeURIComponent(r.report);
          a.textContent = r.report;
          td.appendChild(a);
        } else td.textContent = c;
        if (i === 2 && r) td.className = r.ok ? "ok result" : "bad result";
        if (i === 10 && h && h.in_spec !== null) td.className = h.in_spec ? "ok health-verdict" : "bad health-verdict";
        tr.appendChild(td);
      });
      rows.push(tr);
      if (!driftTools.has(t.tool_id)) { driftTools.add(t.tool_id); loadDrift(t.tool_id); }
    }
    body.replaceChildren(...rows);
  }

  function render(s) {
    text("cell", s.cell);
    text("version", "v" + s.version + " config " + s.config_hash);
    renderState(s); renderJob(s); renderHealth(s); renderImage(s); renderResults(s);
  }

  // --- drift plot: one SVG per tool, three panels (x, y, z), um relative to the first cal
  const SVG = "http://www.w3.org/2000/svg";
  function el(name, attrs, parent) {
    const e = document.createElementNS(SVG, name);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  function drawDrift(tool, results) {
    let box = $("drift-" + tool);
    if (!box) {
      box = document.createElement("div");
      box.id = "drift-" + tool; box.className = "drift-tool";
      $("drift").appendChild(box);
    }
    box.replaceChildren();
    const h3 = document.createElement("h3"); h3.textContent = "tool " + tool; box.appendChild(h3);
    const cals = results.filter((r) => r.job_id === 1 && r.ok && r.tcp_mm && r.time);
    const vers = results.filter((r) => r.job_id === 2 && r.tcp_mm && r.time);
    if (!cals.length) { const p = document.createElement("p"); p.className = "muted"; p.textContent = "no good pivot calibration yet"; box.appendChild(p); return; }
    const ref = cals[0].tcp_mm;
    const pts = cals.concat(vers);
    let t0 = Math.min(...pts.map((r) => r.time)), t1 = Math.max(...pts.map((r) => r.time));
    if (t1 - t0 < 1) { t0 -= 30; t1 += 30; }
    const W = 960, PH = 90, L = 60, R = 10, G = 16;
    const svg = el("svg", { viewBox: "0 0 " + W + " " + (3 * (PH + G) + 20), role: "img", "aria-label": "TCP drift of tool " + tool }, box);
    const X = (t) => L + (W - L - R) * (t - t0) / (t1 - t0);
    ["x", "y", "z"].forEach((axis, k) => {
      const top = k * (PH + G) + 4;
      const vals = pts.map((r) => (r.tcp_mm[k] - ref[k]) * 1000).filter((v) => isFinite(v));
      let lo = Math.min(0, ...vals), hi = Math.max(0, ...vals);
      if (hi - lo < 2) { lo -= 1; hi += 1; }
      const Y = (v) => top + PH - PH * (v - lo) / (hi - lo);
      el("rect", { x: L, y: top, width: W - L - R, height: PH, fill: "#fff", class: "axis-line", "fill-opacity": 1 }, svg);
      el("line", { x1: L, x2: W - R, y1: Y(0), y2: Y(0), class: "grid-line" }, svg);
      el("text", { x: 4, y: top + 12 }, svg).textContent = axis + " (\u00b5m)";
      el("text", { x: 4, y: top + PH }, svg).textContent = lo.toFixed(1);
      el("text", { x: 4, y: top + 26 }, svg).textContent = hi.toFixed(1);
      const line = cals.map((r) => X(r.time).toFixed(1) + "," + Y((r.tcp_mm[k] - ref[k]) * 1000).toFixed(1));
      el("polyline", { points: line.join(" "), class: "series" }, svg);
      cals.forEach((r) => {
        const c = el("circle", { cx: X(r.time), cy: Y((r.tcp_mm[k] - ref[k]) * 1000), r: 3, class: "cal" }, svg);
        el("title", {}, c).textContent = "calibration " + utc(r.time) + ": " + triple(r.tcp_mm) + " mm, u95 " + mm(r.tcp_u95_mm);
      });
      vers.forEach((r) => {
        const x = X(r.time), y = Y((r.tcp_mm[k] - ref[k]) * 1000);
        let m;
        if (r.ok) m = el("path", { d: "M" + x + "," + (y - 5) + " l5,5 l-5,5 l-5,-5 z", class: "ver-ok" }, svg);
        else m = el("path", { d: "M" + (x - 4) + "," + (y - 4) + " l8,8 M" + (x + 4) + "," + (y - 4) + " l-8,8", class: "ver-bad" }, svg);
        el("title", {}, m).textContent = "verify " + (r.ok ? "passed" : "failed (" + r.code + ")") + " " + utc(r.time) + ", max offset " + mm(r.max_offset_mm) + " mm";
      });
    });
    el("text", { x: L, y: 3 * (PH + G) + 14 }, svg).textContent = utc(t0);
    el("text", { x: W - R - 120, y: 3 * (PH + G) + 14 }, svg).textContent = utc(t1);
    drawHealth(box, tool, results);
  }
  // --- tool-health trend: per figure its value over time, the limit as a dashed line, a
  // result beyond a limit in red (beside the drift plot, same time axis per tool)
  const HEALTH_PANELS = [
    ["tip_radius_um", "tip radius (\u00b5m)", "tip_radius_um"],
    ["out_of_roundness_um", "out-of-roundness (\u00b5m)", "out_of_roundness_um"],
    ["ball_offset_um", "ball offset (\u00b5m)", "ball_offset_um"],
    ["stem_angle_deg", "stem angle (deg)", "stem_angle_deg"],
  ];
  function drawHealth(box, tool, results) {
    const pts = results.filter((r) => r.health && r.time);
    if (!pts.length) return;
    const h4 = document.createElement("h3"); h4.textContent = "tool " + tool + " health"; box.appendChild(h4);
    let t0 = Math.min(...pts.map((r) => r.time)), t1 = Math.max(...pts.map((r) => r.time));
    if (t1 - t0 < 1) { t0 -= 30; t1 += 30; }
    const W = 960, PH = 70, L = 60, R = 10, G = 14;
    const svg = el("svg", { viewBox: "0 0 " + W + " " + (4 * (PH + G) + 20), role: "img", "aria-label": "tool health of tool " + tool, id: "health-" + tool }, box);
    const X = (t) => L + (W - L - R) * (t - t0) / (t1 - t0);
    HEALTH_PANELS.forEach(([key, label, limitKey], k) => {
      const top = k * (PH + G) + 4;
      const vals = pts.map((r) => r.health[key]).filter((v) => v !== null && isFinite(v));
      const lastLimits = (pts[pts.length - 1].health.limits || {})[limitKey];
      const limits = lastLimits === undefined || lastLimits === null ? [] : [].concat(lastLimits);
      const all = vals.concat(limits);
      if (!all.length) return;
      let lo = Math.min(...all), hi = Math.max(...all);
      if (hi - lo < 1e-6) { lo -= 1; hi += 1; } else { const m = 0.1 * (hi - lo); lo -= m; hi += m; }
      const Y = (v) => top + PH - PH * (v - lo) / (hi - lo);
      el("rect", { x: L, y: top, width: W - L - R, height: PH, fill: "#fff", class: "axis-line", "fill-opacity": 1 }, svg);
      el("text", { x: 4, y: top + 12 }, svg).textContent = label;
      limits.forEach((v) => el("line", { x1: L, x2: W - R, y1: Y(v), y2: Y(v), class: "limit-line" }, svg));
      const line = pts.filter((r) => r.health[key] !== null).map((r) => X(r.time).toFixed(1) + "," + Y(r.health[key]).toFixed(1));
      el("polyline", { points: line.join(" "), class: "series" }, svg);
      pts.forEach((r) => {
        const v = r.health[key];
        if (v === null || !isFinite(v)) return;
        const out = (r.health.out || []).indexOf(key) >= 0;
        const c = el("circle", { cx: X(r.time), cy: Y(v), r: 3, class: out ? "health-out" : "cal" }, svg);
        el("title", {}, c).textContent = r.job + " " + utc(r.time) + ": " + mm(v, 3) + (out ? " OUT of specification" : "");
      });
    });
  }
  function loadDrift(tool) {
    fetch("/api/results?tool=" + tool).then((r) => r.ok ? r.json() : null).then((d) => {
      if (d && d.tools && d.tools.length) drawDrift(tool, d.tools[0].results);
    }).catch(() => {});
  }

  function connect() {
    const source = new EventSource("/api/events");
    source.addEventListener("open", () => { const l = $("link"); l.textContent = "live"; l.className = "link up"; });
    source.addEventListener("error", () => { const l = $("link"); l.textContent = "reconnecting"; l.className = "link down"; });
    source.addEventListener("status", (ev) => render(JSON.parse(ev.data)));
    source.addEventListener("result", (ev) => { const r = JSON.parse(ev.data); loadDrift(r.tool_id); });
  }
  // an image is shown only once it has loaded: no broken-image icon before the first job,
  // after a restart or when a report's file is gone; the placeholder says why instead
  ["x", "y"].forEach((view) => {
    const img = $("img-" + view), none = $("img-" + view + "-none");
    img.addEventListener("load", () => { img.hidden = false; none.hidden = true; });
    img.addEventListener("error", () => { img.hidden = true; none.hidden = false; none.textContent = "image not available"; });
  });
  fetch("/api/status").then((r) => r.json()).then(render).catch(() => {});
  connect();
})();
