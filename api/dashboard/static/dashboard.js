/* barrel-tuner dashboard: the charts (uPlot) and the live progress of a job page.
   Data comes from <script type="application/json"> elements of the page, from the job's
   event stream (htmx SSE extension on /v1/jobs/{id}/events: "sse:progress" events here) and
   from /jobs/{id}/trajectory/{i}. Same origin only; no eval. */
(function () {
  "use strict";

  var COLORS = ["#1f6fb4", "#d1495b", "#2a9d4b", "#8e44ad", "#e67e22"];
  var LIMIT = "#c0392b";
  var BAND = "rgba(46, 160, 67, 0.16)";

  function readJson(id) {
    var el = document.getElementById(id);
    if (!el) return null;
    try { return JSON.parse(el.textContent); } catch (e) { return null; }
  }

  function widthOf(el) {
    return Math.max(280, Math.floor(el.getBoundingClientRect().width || el.clientWidth || 600));
  }

  function mount(el, opts, data) {
    if (el._plot) el._plot.destroy();
    el.textContent = "";
    opts.width = widthOf(el);
    el._plot = new uPlot(opts, data, el);
    el.dataset.drawn = "true";
    return el._plot;
  }

  function constant(xs, v) { return xs.map(function () { return v; }); }

  /* a horizontal band [lo, hi] under the series */
  function bandHook(lo, hi) {
    return function (u) {
      var ctx = u.ctx, b = u.bbox;
      var y0 = Math.max(b.top, u.valToPos(hi, "y", true));
      var y1 = Math.min(b.top + b.height, u.valToPos(lo, "y", true));
      if (!(y1 > y0)) return;
      ctx.save();
      ctx.fillStyle = BAND;
      ctx.fillRect(b.left, y0, b.width, y1 - y0);
      ctx.restore();
    };
  }

  var SYNC = { key: "trajectory" };

  function baseOpts(yLabel, height) {
    return {
      height: height || 230,
      cursor: { sync: SYNC },
      legend: { live: true },
      scales: { x: { time: false } },
      axes: [
        { label: "time [s]", size: 36 },
        { label: yLabel, size: 64 }
      ],
      series: [{ label: "t [s]", value: function (u, v) { return v == null ? "-" : v.toFixed(3); } }]
    };
  }

  function lineSeries(label, color, opts) {
    var s = { label: label, stroke: color, width: 1.5, points: { show: false } };
    for (var k in opts || {}) s[k] = opts[k];
    return s;
  }

  /* runs: [{label, phi, err, u}], shared t and ref, limits */
  function drawTrajectory(root, t, ref, runs, limits) {
    var maxA = limits.max_angle_deg, lo = limits.in_place_low_deg, hi = limits.in_place_high_deg;
    var margin = limits.margin_deg || 0, rated = limits.rated_flow_lpm;
    var panels = {};
    root.querySelectorAll("[data-panel]").forEach(function (el) { panels[el.dataset.panel] = el; });

    function angleChart(el, zoom) {
      var o = baseOpts("angle [deg]");
      var d = [t, ref];
      o.series.push(lineSeries("reference", "#222", { dash: [6, 4], width: 1 }));
      runs.forEach(function (r, i) { o.series.push(lineSeries(r.label, COLORS[i % COLORS.length])); d.push(r.phi); });
      o.series.push(lineSeries("limit " + maxA + " deg", LIMIT, { dash: [3, 3], width: 1 }));
      d.push(constant(t, maxA));
      if (margin > 0) {
        o.series.push(lineSeries("limit - margin", LIMIT, { dash: [1, 3], width: 1 }));
        d.push(constant(t, maxA - margin));
      }
      o.hooks = { drawAxes: [bandHook(lo, hi)] };
      if (zoom) {
        var span = hi - lo;
        o.scales.y = { auto: false, range: [lo - 0.75 * span, maxA + 0.25 * span] };
        var start = t.length ? t[0] : 0;
        for (var k = 0; k < ref.length; k++) { if (ref[k] != null && ref[k] >= lo - 0.75 * span) { start = t[k]; break; } }
        o.scales.x = { time: false, auto: false, range: [Math.max(t[0], start - 0.3), t[t.length - 1]] };
      }
      mount(el, o, d);
    }

    if (panels.angle) angleChart(panels.angle, false);
    if (panels.zoom) angleChart(panels.zoom, true);
    if (panels.err) {
      var o = baseOpts("error [deg]");
      var d = [t];
      runs.forEach(function (r, i) { o.series.push(lineSeries(r.label, COLORS[i % COLORS.length], { width: 1 })); d.push(r.err); });
      mount(panels.err, o, d);
    }
    if (panels.u) {
      var ou = baseOpts("flow demand u [L/min]");
      var du = [t];
      runs.forEach(function (r, i) { ou.series.push(lineSeries(r.label, COLORS[i % COLORS.length], { width: 1 })); du.push(r.u); });
      ou.series.push(lineSeries("valve rated flow", LIMIT, { dash: [3, 3], width: 1 }));
      du.push(constant(t, rated));
      ou.series.push(lineSeries("-rated", LIMIT, { dash: [3, 3], width: 1 }));
      du.push(constant(t, -rated));
      mount(panels.u, ou, du);
    }
  }

  function trajectoryChart(root) {
    var tr = readJson(root.dataset.source);
    if (!tr || !tr.t) return;
    root._traj = tr;
    drawTrajectory(root, tr.t, tr.ref, [{ label: "angle (" + tr.scenario + ")", phi: tr.phi, err: tr.err, u: tr.u }], tr.limits);
  }

  function overlayChart(root) {
    var ov = readJson(root.dataset.source);
    if (!ov || !ov.t || !ov.t.length) return;
    var runs = ov.labels.map(function (label, i) { return { label: label, phi: ov.phi[i], err: ov.err[i], u: ov.u[i] }; });
    drawTrajectory(root, ov.t, ov.ref, runs, ov.limits);
  }

  /* best objective vs simulations, log y; points appended by the live updates */
  function historyChart(el) {
    var pts = readJson(el.dataset.source) || [];
    el._points = pts.filter(function (p) { return p[1] > 0; });
    drawHistory(el);
  }

  function drawHistory(el) {
    var pts = el._points || [];
    var xs = pts.map(function (p) { return p[0]; });
    var ys = pts.map(function (p) { return p[1]; });
    if (el._plot && el._plotWidth === widthOf(el)) { el._plot.setData([xs, ys]); return; }
    var o = {
      height: 240,
      scales: { x: { time: false }, y: { distr: 3 } },
      axes: [{ label: el.dataset.xLabel || "simulations", size: 36 },
             { label: el.dataset.yLabel || "best rmse_deg (log)", size: 72 }],
      series: [
        { label: el.dataset.xLabel || "simulations" },
        { label: el.dataset.yLabel ? "best" : "best objective [deg]", stroke: COLORS[0], width: 2, points: { show: true, size: 5 },
          paths: uPlot.paths.stepped({ align: 1 }) }
      ]
    };
    mount(el, o, [xs, ys]);
    el._plotWidth = widthOf(el);
  }

  function init(root) {
    var nodes = [];
    if (root.matches && root.matches("[data-chart]")) nodes.push(root);
    root.querySelectorAll && root.querySelectorAll("[data-chart]").forEach(function (n) { nodes.push(n); });
    nodes.forEach(function (el) {
      var kind = el.dataset.chart;
      if (kind === "history") historyChart(el);
      else if (kind === "trajectory") trajectoryChart(el);
      else if (kind === "overlay") overlayChart(el);
    });
  }

  /* ------------------------------------------------------------ live job page */

  function fmt(v) {
    if (v == null || !isFinite(v)) return "-";
    return Number(v).toPrecision(4).replace(/(\.\d*?)0+(e|$)/, "$1$2").replace(/\.(e|$)/, "$1");
  }

  function setText(id, text) { var el = document.getElementById(id); if (el) el.textContent = text; }

  function onProgress(status) {
    var job = document.getElementById("job");
    if (!job || job.dataset.jobId !== status.id) return;
    window.tunerProgressEvents = (window.tunerProgressEvents || 0) + 1;  /* read by the e2e test */
    var p = status.progress || {};
    var budget = p.budget_simulations || (status.budget && status.budget.max_simulations) || null;
    var state = document.getElementById("state");
    if (state) { state.textContent = status.state; state.className = "state state-" + status.state; }
    job.dataset.state = status.state;
    var bar = document.getElementById("progress-bar");
    if (bar) { if (budget) bar.max = budget; bar.value = p.simulations || 0; }
    setText("sims", String(p.simulations || 0));
    setText("budget", budget ? String(budget) : "-");
    setText("best", fmt(p.best_objective));
    setText("attempts", status.attempts + "/" + status.max_attempts);
    setText("phase", p.phase ? " · phase " + p.phase : "");
    if (status.started_at && !status.finished_at) {
      var s = (Date.now() - Date.parse(status.started_at)) / 1000;
      if (isFinite(s) && s >= 0) setText("wall", s < 60 ? s.toFixed(1) + " s" : Math.floor(s / 60) + " min " + String(Math.round(s % 60)).padStart(2, "0") + " s");
    }
    if (status.cancel_requested) {
      var btn = document.getElementById("cancel");
      if (btn) btn.disabled = true;
      setText("cancel-note", "cancel requested");
    }
    var chart = document.getElementById("history-chart");
    if (chart && p.best_objective > 0) {
      var pts = chart._points || (chart._points = []);
      var last = pts[pts.length - 1];
      if (!last || last[0] !== p.simulations || last[1] !== p.best_objective) {
        if (!last || p.simulations >= last[0]) pts.push([p.simulations, p.best_objective]);
        drawHistory(chart);
      }
    }
  }

  /* a calibration page (/calibrations/{id}): its status documents (CalibrationStatus) */
  function onCalibrationProgress(status) {
    var page = document.getElementById("calibration");
    if (!page || page.dataset.calibrationId !== status.id) return;
    window.tunerProgressEvents = (window.tunerProgressEvents || 0) + 1;
    var p = status.progress || {};
    var state = document.getElementById("state");
    if (state) { state.textContent = status.state; state.className = "state state-" + status.state; }
    page.dataset.state = status.state;
    setText("evaluations", String(p.evaluations || 0));
    setText("best", fmt(p.best_weighted_rms));
    setText("attempts", status.attempts + "/" + status.max_attempts);
    setText("phase", p.phase ? " · " + p.phase : "");
    if (status.cancel_requested) {
      var btn = document.getElementById("cancel");
      if (btn) btn.disabled = true;
      setText("cancel-note", "cancel requested");
    }
    var chart = document.getElementById("history-chart");
    if (chart && p.best_weighted_rms > 0) {
      var pts = chart._points || (chart._points = []);
      var last = pts[pts.length - 1];
      if (!last || (p.evaluations >= last[0] && (last[0] !== p.evaluations || last[1] !== p.best_weighted_rms))) {
        pts.push([p.evaluations, p.best_weighted_rms]);
        drawHistory(chart);
      }
    }
  }

  document.addEventListener("sse:progress", function (e) {
    var data = e.detail && e.detail.data;
    if (typeof data !== "string") return;
    var status;
    try { status = JSON.parse(data); } catch (err) { return; /* not a status document */ }
    if (status && status.links && String(status.links.self).indexOf("/v1/calibrations/") === 0) onCalibrationProgress(status);
    else onProgress(status);
  });

  /* scenario selector of the trajectory */
  document.addEventListener("change", function (e) {
    var sel = e.target;
    if (!sel || sel.id !== "traj-scenario") return;
    var root = document.getElementById("trajectory");
    fetch("/jobs/" + encodeURIComponent(sel.dataset.jobId) + "/trajectory/" + encodeURIComponent(sel.value),
          { credentials: "same-origin", headers: { "Accept": "application/json" } })
      .then(function (r) { return r.ok ? r.json() : null; })
      .then(function (tr) {
        if (!tr || !root) return;
        drawTrajectory(root, tr.t, tr.ref, [{ label: "angle (" + tr.scenario + ")", phi: tr.phi, err: tr.err, u: tr.u }], tr.limits);
      });
  });

  var resizeTimer = null;
  window.addEventListener("resize", function () {
    clearTimeout(resizeTimer);
    resizeTimer = setTimeout(function () {
      document.querySelectorAll("[data-chart]").forEach(function (el) {
        if (el.dataset.chart === "history") { el._plot && el._plot.destroy(); el._plot = null; drawHistory(el); }
        else init(el);
      });
    }, 200);
  });

  function start() {
    if (window.htmx) htmx.onLoad(init); else init(document.body);
  }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
