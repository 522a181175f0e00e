// bfly monitor page: polls /api/data for samples newer than the last it has, keeps them per
// robot (the server keeps the same window), and draws them with uPlot. No build step.
// Everything from a stream or a file is data, never markup: every string that reaches
// innerHTML goes through esc(), numbers through fmt()/num() (a string is no number).
"use strict";
(function () {
  const COLORS = ["#2563eb", "#dc2626", "#16a34a", "#9333ea", "#ea580c", "#0891b2", "#ca8a04", "#db2777"];
  const POLL_MS = 250;
  const FIELDS = ["x", "t", "state", "h", "s", "xi1", "xi2", "xi3", "u_ff", "u_stab", "u_sync",
                  "torque_nm", "lateness_max_s", "compute_max_s", "overruns", "clipped"];
  const S = { since: 0, cols: null, robots: new Map(), snap: null, charts: {}, chartKeys: {},
              selected: null, polls: 0, errors: 0, lastOk: null };
  window.bfly = S;

  const fmt = (v, d = 3) => (v === null || v === undefined || !isFinite(v)) ? "-" : Number(v).toFixed(d);
  const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
  const num = (v) => (typeof v === "number" && isFinite(v)) ? v : null;
  const CONDITIONS = { "live": "live", "no data": "nodata", "gone": "gone", "recorded": "recorded" };

  function track(key, idx) {
    let st = S.robots.get(key);
    if (!st) {
      st = { key, color: COLORS[S.robots.size % COLORS.length], info: null, lastSeq: 0 };
      for (const f of FIELDS) st[f] = [];
      S.robots.set(key, st);
    }
    return st;
  }

  function ingest(snap) {
    S.cols = snap.cols;
    const idx = {};
    for (const f of FIELDS) idx[f] = snap.cols.indexOf(f);
    const xMin = snap.now_x - snap.keep_s;
    for (const r of snap.robots) {
      const st = track(String(r.key));
      st.info = r;
      for (const row of r.rows) {
        if (!(row[0] > st.lastSeq)) continue;        // already have it (an answer cut short)
        st.lastSeq = row[0];
        for (const f of FIELDS) st[f].push(num(row[idx[f]]));
      }
      let cut = 0;
      if (snap.mode !== "file") while (cut < st.x.length && st.x[cut] < xMin) cut++;
      if (cut > 0) for (const f of FIELDS) st[f].splice(0, cut);
    }
    // every robot the monitor still lists, with its condition now; the others are dropped
    const listed = new Set();
    for (const [key, cond, age, auth] of snap.index || []) {
      const st = S.robots.get(String(key));
      listed.add(String(key));
      if (st && st.info) Object.assign(st.info, { condition: cond, age_s: age, auth });
    }
    if (snap.index) for (const k of [...S.robots.keys()]) if (!listed.has(k)) S.robots.delete(k);
    S.since = snap.seq;
    S.snap = snap;
  }

  // -- the table ------------------------------------------------------------------------
  function lastFinite(a) {
    for (let i = a.length - 1; i >= 0 && i >= a.length - 50; i--) if (a[i] !== null) return a[i];
    return null;
  }
  function recentMax(st, f, seconds) {
    let m = null;
    const x1 = st.x.length ? st.x[st.x.length - 1] : 0;
    for (let i = st.x.length - 1; i >= 0 && st.x[i] >= x1 - seconds; i--)
      if (st[f][i] !== null && (m === null || st[f][i] > m)) m = st[f][i];
    return m;
  }
  function rejectedText(status) {
    // the robot's own counters rejected.<reason>: only numbers are summed; every key and
    // value is shown escaped
    const rj = [];
    let n = 0;
    for (const [k, v] of Object.entries(status || {}))
      if (k.startsWith("rejected.")) { rj.push([k.slice(9), v]); if (num(v) !== null) n += v; }
    if (!rj.length || (!n && rj.every(([, v]) => num(v) !== null)))
      return status && "accepted" in status ? "0" : "-";
    return esc(n) + " (" + rj.map(([k, v]) => `${esc(k)} ${esc(v)}`).join(", ") + ")";
  }
  function droppedText(r) {
    const d = Object.entries(r.dropped || {});
    return d.length ? d.map(([k, v]) => `${esc(k)} ${esc(v)}`).join(", ") : "0";
  }
  function authText(r) {
    if (r.auth === true) return `<td class="live">yes</td>`;
    if (r.auth === false) return `<td class="gone">NOT authenticated</td>`;
    return `<td>-</td>`;
  }
  function renderTable() {
    const body = document.querySelector("#robots tbody");
    if (!S.robots.size) { if (S.snap && S.snap.robots) body.innerHTML = ""; return; }
    const rows = [];
    for (const st of S.robots.values()) {
      const r = st.info, s = r.status || {};
      const live = r.condition === "live" || r.condition === "recorded";
      const nd = `<td class="nodata">no data</td>`;
      const cls = CONDITIONS[r.condition] || "";
      const xi = [lastFinite(st.xi1), lastFinite(st.xi2), lastFinite(st.xi3)];
      const xin = xi.every((v) => v !== null) ? Math.hypot(...xi) : null;
      const late = recentMax(st, "lateness_max_s", 5);
      const sees = Array.isArray(s.active) ? (s.active.length ? s.active.map(String).join(", ") : "nobody") : "-";
      const reason = r.gone_reason || s.stop_reason || "";
      rows.push(`<tr data-key="${esc(r.key)}"><td><span class="swatch" style="background:${st.color}"></span>${esc(r.key)}</td>` +
        `<td class="${cls}">${esc(r.condition)}${r.condition === "no data" && r.age_s !== null ? " for " + fmt(r.age_s, 1) + " s" : ""}</td>` +
        `<td>${esc(live ? (s.state || "-") : (r.condition === "gone" ? (s.state === "STOPPED" ? "STOPPED" : "gone") : "no data"))}</td>` +
        (live ? `<td>${fmt(lastFinite(st.h), 3)} s</td><td>${fmt(xin, 3)}</td><td>${fmt(lastFinite(st.torque_nm), 4)} N&middot;m</td>` +
                `<td>${late === null ? "-" : fmt(late * 1e3, 2) + " ms"}</td><td>${fmt(lastFinite(st.overruns), 0)}</td>`
              : nd + nd + nd + nd + nd) +
        `<td>${esc(live ? sees : "-")}</td><td>${rejectedText(s)}</td><td class="reason">${esc(reason)}</td>` +
        authText(r) + `<td>${droppedText(r)}</td></tr>`);
    }
    body.innerHTML = rows.join("");
    const snap = S.snap;
    const rj = Object.entries(snap.rejected || {}).map(([k, v]) => `${k} ${v}`).join(", ");
    const dr = Object.entries(snap.dropped_rows || {}).map(([k, v]) => `${k} ${v}`).join(", ");
    const caps = snap.caps || {};
    document.getElementById("source").textContent =     // textContent: never markup
      (snap.mode === "file" ? "recorded run: " : "live: ") + (snap.source || "") +
      ` - ${snap.received || 0} messages` + (rj ? `, monitor rejected ${rj}` : "") +
      (dr ? `; rows dropped ${dr}` : "") + (snap.tracks_dropped ? `; ${snap.tracks_dropped} robots dropped` : "") +
      ` - keeps ${snap.rows_kept || 0} rows (caps: ${caps.robots} robots, ${caps.rows_per_robot} rows a robot, ` +
      `${caps.rows_total} in all)`;
  }

  // -- charts ---------------------------------------------------------------------------
  function widthOf(id, full) {
    const el = document.getElementById(id);
    return Math.max(300, (el.clientWidth || (full ? 1200 : 580)) - 4);
  }
  function makeChart(id, series, data, height, yLabel, full) {
    const old = S.charts[id];
    if (old) old.destroy();
    const opts = {
      width: widthOf(id, full), height, series: [{ label: "t (s)" }].concat(series),
      scales: { x: { time: false } },
      axes: [{ label: "monitor time (s)", size: 36 }, { label: yLabel, size: 62 }],
      legend: { live: true }, cursor: { drag: { x: true, y: false } },
    };
    S.charts[id] = new uPlot(opts, data, document.getElementById(id));
    return S.charts[id];
  }
  function setChart(id, key, build) {
    // rebuild when the set of series changed, else only swap the data
    const [series, data, height, yLabel, full] = build();
    if (S.chartKeys[id] !== key || !S.charts[id]) {
      S.chartKeys[id] = key;
      makeChart(id, series, data, height, yLabel, full);
    } else {
      S.charts[id].setData(data);
    }
  }
  function fleetChart(id, field, scale, yLabel) {
    const robots = [...S.robots.values()].filter((st) => st.x.length);
    if (!robots.length) return;
    const key = robots.map((st) => st.key).join(",");
    setChart(id, key, () => {
      const tables = robots.map((st) => [st.x, scale === 1 ? st[field] : st[field].map((v) => v === null ? null : v * scale)]);
      const data = tables.length === 1 ? tables[0] : uPlot.join(tables);
      const series = robots.map((st) => ({ label: "robot " + st.key, stroke: st.color, width: 1.5,
                                           value: (u, v) => fmt(v, scale === 1 ? 3 : 2) }));
      return [series, data, 230, yLabel, true];
    });
  }
  function robotCharts() {
    const st = S.robots.get(S.selected);
    if (!st || !st.x.length) return;
    const ms = (a) => a.map((v) => v === null ? null : v * 1e3);
    const lim = num(st.info.status && st.info.status.torque_limit_nm);
    const limUp = st.x.map(() => lim);
    const limDn = limUp.map((v) => v === null ? null : -v);
    const k = st.key;
    setChart("r_hs", k, () => [[{ label: "h", stroke: "#2563eb", width: 1.5 }, { label: "s", stroke: "#ea580c" }],
                                [st.x, st.h, st.s], 190, "s", false]);
    setChart("r_xi", k, () => [[{ label: "xi1 (rad)", stroke: "#2563eb" }, { label: "xi2 (rad/s)", stroke: "#16a34a" },
                                 { label: "xi3 (rad/s)", stroke: "#dc2626" }],
                                [st.x, st.xi1, st.xi2, st.xi3], 190, "xi", false]);
    setChart("r_tq", k, () => [[{ label: "torque", stroke: "#111827", width: 1.5 }, { label: "u_ff", stroke: "#9ca3af" },
                                 { label: "u_stab", stroke: "#2563eb" }, { label: "u_sync", stroke: "#ea580c" },
                                 { label: "+clamp", stroke: "#b91c1c", dash: [6, 4] }, { label: "-clamp", stroke: "#b91c1c", dash: [6, 4] }],
                                [st.x, st.torque_nm, st.u_ff, st.u_stab, st.u_sync, limUp, limDn], 190, "N·m", false]);
    setChart("r_tm", k, () => [[{ label: "lateness max", stroke: "#dc2626" }, { label: "compute max", stroke: "#2563eb" }],
                                [st.x, ms(st.lateness_max_s), ms(st.compute_max_s)], 190, "ms", false]);
  }
  function renderTabs() {
    const tabs = document.getElementById("tabs");
    const keys = [...S.robots.keys()];
    if (!S.selected || !S.robots.has(S.selected)) S.selected = keys[0] || null;
    const html = keys.map((k) => `<button data-key="${esc(k)}" class="${k === S.selected ? "on" : ""}">${esc(k)}</button>`).join("");
    if (tabs.innerHTML !== html) tabs.innerHTML = html;
  }
  document.addEventListener("click", (ev) => {
    const b = ev.target.closest("#tabs button");
    if (b) { S.selected = b.dataset.key; renderTabs(); robotCharts(); }
  });

  function render() {
    const notes = new Set([...S.robots.values()].map((st) => st.info && st.info.status && st.info.status.timing_note)
                          .filter(Boolean).map(String));
    document.getElementById("late_note").textContent = notes.size ? "- " + [...notes].join("; ") : "";
    renderTable();
    renderTabs();
    fleetChart("fleet_h", "h", 1, "h (s)");
    fleetChart("fleet_late", "lateness_max_s", 1e3, "ms");
    robotCharts();
  }

  function tick() {
    const clock = document.getElementById("clock");
    if (S.snap) clock.textContent = `monitor time ${fmt(S.snap.now_x, 1)} s` +
      (S.lastOk && Date.now() - S.lastOk > 2000 ? " - monitor not answering" : "");
  }

  async function poll() {
    try {
      const resp = await fetch(`/api/data?since=${S.since}`, { cache: "no-store" });
      if (!resp.ok) throw new Error(resp.status);
      ingest(await resp.json());
      S.lastOk = Date.now();
      S.polls++;
      render();
    } catch (e) {
      S.errors++;
    }
    tick();
    if (S.snap && S.snap.more) setTimeout(poll, 0);          // an answer cut short: the rest
    else if (!S.snap || S.snap.mode !== "file") setTimeout(poll, POLL_MS);
  }
  window.addEventListener("resize", () => {
    for (const [id, ch] of Object.entries(S.charts)) ch.setSize({ width: widthOf(id, id.startsWith("fleet")), height: ch.height });
  });
  poll();
})();
