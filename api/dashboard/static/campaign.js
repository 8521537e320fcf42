/* barrel-tuner dashboard: the campaign page (/campaigns/{id}). Runs dropped on #drop-zone are
   posted as multipart parts named "run" to /campaigns/{id}/runs (the page's own form route,
   CSRF token in the header) and the answer, the page's main section, replaces it; a running
   round's status documents (RoundStatus, htmx SSE on /v1/campaigns/{id}/rounds/{n}/events:
   "sse:progress") update its live card. Same origin only; no eval. */
(function () {
  "use strict";

  function csrf() {
    var m = document.cookie.match(/(?:^|;\s*)tuner_csrf=([^;]+)/);
    return m ? decodeURIComponent(m[1]) : "";
  }

  function setText(id, text) { var el = document.getElementById(id); if (el) el.textContent = text; }

  function fmt(v) {
    if (v == null || !isFinite(v)) return "-";
    return Number(v).toPrecision(4).replace(/(\.\d*?)0+(e|$)/, "$1$2").replace(/\.(e|$)/, "$1");
  }

  function replacePanel(html) {
    var old = document.getElementById("campaign");
    if (!old) return;
    var holder = document.createElement("div");
    holder.innerHTML = html;
    var fresh = holder.querySelector("#campaign");
    if (!fresh) return;
    old.replaceWith(fresh);
    if (window.htmx) htmx.process(fresh);
  }

  function upload(zone, files) {
    var csv = Array.prototype.filter.call(files, function (f) { return f && f.name; });
    if (!csv.length) return;
    var body = new FormData();
    body.append("csrf_token", csrf());
    csv.forEach(function (f) { body.append("run", f, f.name); });
    zone.classList.add("busy");
    fetch(zone.dataset.uploadUrl, {
      method: "POST", body: body, credentials: "same-origin",
      headers: { "HX-Request": "true", "X-CSRF-Token": csrf() }
    }).then(function (r) { return r.text().then(function (t) { return { ok: r.ok, text: t }; }); })
      .then(function (res) {
        window.tunerUploads = (window.tunerUploads || 0) + 1;  /* read by the e2e test */
        if (res.ok) replacePanel(res.text);
        else setText("upload-result", "upload failed: " + res.text.replace(/<[^>]*>/g, " ").trim());
      })
      .catch(function (e) { setText("upload-result", "upload failed: " + e); })
      .then(function () { zone.classList.remove("busy"); });
  }

  function zoneOf(e) { return e.target && e.target.closest ? e.target.closest("#drop-zone") : null; }

  document.addEventListener("dragover", function (e) {
    var zone = zoneOf(e);
    if (!zone) return;
    e.preventDefault();
    zone.classList.add("over");
  });
  document.addEventListener("dragleave", function (e) {
    var zone = zoneOf(e);
    if (zone) zone.classList.remove("over");
  });
  document.addEventListener("drop", function (e) {
    var zone = zoneOf(e);
    if (!zone) return;
    e.preventDefault();
    zone.classList.remove("over");
    upload(zone, (e.dataTransfer && e.dataTransfer.files) || []);
  });

  /* a round's status document on the campaign page */
  document.addEventListener("sse:progress", function (e) {
    var data = e.detail && e.detail.data;
    if (typeof data !== "string") return;
    var s;
    try { s = JSON.parse(data); } catch (err) { return; }
    var live = document.getElementById("round-live");
    var page = document.getElementById("campaign");
    if (!s || !live || !page || s.campaign_id !== page.dataset.campaignId || String(s.round) !== live.dataset.round) return;
    window.tunerProgressEvents = (window.tunerProgressEvents || 0) + 1;  /* read by the e2e test */
    var p = s.progress || {};
    var state = document.getElementById("round-state");
    if (state) { state.textContent = s.state; state.className = "state state-" + s.state; }
    setText("round-phase", p.phase || s.state);
    setText("round-sims", String(p.simulations || 0));
    setText("round-best", fmt(p.best_objective));
    if (p.message) setText("round-message", p.message);
    if (s.cancel_requested) {
      var btn = document.getElementById("cancel");
      if (btn) btn.disabled = true;
      setText("cancel-note", "cancel requested");
    }
  });
})();
