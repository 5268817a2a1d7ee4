/* vprloc dashboard: forms that validate before they submit, and live views polling /api/v1.
   No dependencies; the session cookie authenticates the calls, x-vprloc-dashboard marks them as ours. */
(function () {
  "use strict";
  var HEADERS = { "x-vprloc-dashboard": "1" };
  var TERMINAL = ["succeeded", "failed", "cancelled"];
  var MAP_NAME = /^[a-z0-9][a-z0-9_.\-]{0,63}$/;
  var IMAGE_EXT = /\.(png|jpe?g|bmp|tiff?|webp)$/i;

  function detailText(data, status) {
    var d = data && data.detail;
    if (Array.isArray(d)) {
      return d.map(function (e) {
        if (e && typeof e === "object") {
          var loc = (e.loc || []).slice(1).join(".") || "request";
          return loc + ": " + (e.msg || "invalid");
        }
        return String(e);
      }).join("; ");
    }
    if (d) return String(d);
    if (status === 413) return "The upload is too large for this server.";
    return "The request failed (HTTP " + status + ").";
  }

  async function api(method, path, body) {
    var opts = { method: method, headers: Object.assign({}, HEADERS), credentials: "same-origin" };
    if (body instanceof FormData) opts.body = body;
    else if (body !== undefined) { opts.body = JSON.stringify(body); opts.headers["content-type"] = "application/json"; }
    var response;
    try { response = await fetch(path, opts); }
    catch (err) { return { ok: false, status: 0, error: "Cannot reach the server (" + err.message + ")." }; }
    var data = null;
    try { data = await response.json(); } catch (err) { data = null; }
    if (response.status === 401) {
      return { ok: false, status: 401, error: "Your session has ended: sign in again.", data: data };
    }
    return { ok: response.ok, status: response.status, data: data, error: response.ok ? null : detailText(data, response.status) };
  }

  function formError(form, message) {
    var box = form.querySelector("[data-form-error]");
    if (!box) return;
    box.textContent = message || "";
    box.hidden = !message;
    if (message) box.focus && box.setAttribute("tabindex", "-1");
  }
  function formStatus(form, message) {
    var box = form.querySelector("[data-form-status]");
    if (box) box.textContent = message || "";
  }
  function busy(form, on) {
    form.querySelectorAll("button[type=submit]").forEach(function (b) { b.disabled = on; });
  }
  function invalid(form, field, message) {
    formError(form, message);
    if (field) { field.setAttribute("aria-invalid", "true"); field.focus(); }
    return false;
  }
  function clearInvalid(form) {
    form.querySelectorAll("[aria-invalid]").forEach(function (f) { f.removeAttribute("aria-invalid"); });
    formError(form, "");
  }

  /* Plain forms (sign-in): the browser's checks, with our message. */
  document.querySelectorAll("form[data-validate]").forEach(function (form) {
    form.setAttribute("novalidate", "");
    form.addEventListener("submit", function (ev) {
      clearInvalid(form);
      var bad = Array.prototype.find.call(form.elements, function (f) { return f.willValidate && !f.checkValidity(); });
      if (bad) { ev.preventDefault(); invalid(form, bad, bad.dataset.message || bad.validationMessage); }
    });
  });

  /* Map upload: a zip as `archive`, or images as `files`. */
  var upload = document.querySelector("form[data-upload-map]");
  if (upload) upload.addEventListener("submit", async function (ev) {
    ev.preventDefault();
    clearInvalid(upload);
    var name = upload.elements.name, input = upload.elements.files;
    var files = Array.prototype.slice.call(input.files || []);
    if (!MAP_NAME.test(name.value)) return invalid(upload, name, "Map name: 1 to 64 characters, lower case letters, digits and _ . - (starting with a letter or digit).");
    if (!files.length) return invalid(upload, input, "Choose the reference images or one zip archive.");
    var zips = files.filter(function (f) { return /\.zip$/i.test(f.name); });
    if (zips.length && files.length > 1) return invalid(upload, input, "Send either one zip archive or image files, not both.");
    var other = files.filter(function (f) { return !/\.zip$/i.test(f.name) && !IMAGE_EXT.test(f.name); });
    if (other.length) return invalid(upload, input, "'" + other[0].name + "' is not an image file (accepted: .png .jpg .jpeg .bmp .tif .tiff .webp, or a .zip of them).");
    var body = new FormData();
    if (zips.length) body.append("archive", zips[0], zips[0].name);
    else files.forEach(function (f) { body.append("files", f, f.name); });
    if (upload.elements.description.value) body.append("description", upload.elements.description.value);
    busy(upload, true);
    formStatus(upload, "Uploading and checking " + files.length + " file(s)…");
    var r = await api("POST", "/api/v1/maps/" + encodeURIComponent(name.value) + "/versions", body);
    busy(upload, false);
    if (!r.ok) { formStatus(upload, ""); return invalid(upload, input, "Upload rejected: " + r.error); }
    formStatus(upload, "Stored " + r.data.n_places + " places as " + r.data.map + " v" + r.data.version + ".");
    window.location.assign("/ui/maps/" + encodeURIComponent(r.data.map) + "#v" + r.data.version);
  });

  /* Train a map version. */
  document.querySelectorAll("form[data-train]").forEach(function (form) {
    form.addEventListener("submit", async function (ev) {
      ev.preventDefault();
      clearInvalid(form);
      var techniques = Array.prototype.filter.call(form.querySelectorAll("input[name=techniques]"), function (c) { return c.checked; })
        .map(function (c) { return c.value; });
      if (!techniques.length) return invalid(form, form.querySelector("input[name=techniques]"), "Choose at least one technique to train.");
      var epochs = form.elements.epochs, seed = form.elements.seed;
      if (epochs.value && (!/^\d+$/.test(epochs.value) || +epochs.value < 1 || +epochs.value > 1000)) return invalid(form, epochs, "Epochs: a whole number from 1 to 1000, or empty for the default schedule.");
      if (!/^\d+$/.test(seed.value || "0")) return invalid(form, seed, "Seed: a whole number, 0 or more.");
      var params = {};
      if (epochs.value && techniques.indexOf("region_drosonet") >= 0) params.region_drosonet = { epochs: +epochs.value };
      busy(form, true);
      var r = await api("POST", "/api/v1/jobs/train", { map: form.dataset.map, version: +form.dataset.version, techniques: techniques, params: params, seed: +(seed.value || 0) });
      busy(form, false);
      if (!r.ok) return invalid(form, null, "Training not started: " + r.error);
      window.location.assign("/ui/jobs/" + r.data.id);
    });
  });

  /* Split "a, b(c,d), e" at top-level commas. */
  function splitMethods(text) {
    var out = [], depth = 0, cur = "";
    for (var i = 0; i < text.length; i++) {
      var ch = text[i];
      if (ch === "(") depth++;
      if (ch === ")") depth--;
      if (ch === "," && depth === 0) { if (cur.trim()) out.push(cur.trim()); cur = ""; } else cur += ch;
    }
    if (cur.trim()) out.push(cur.trim());
    return out;
  }

  /* Start an evaluation. */
  var evalForm = document.querySelector("form[data-evaluate]");
  if (evalForm) evalForm.addEventListener("submit", async function (ev) {
    ev.preventDefault();
    clearInvalid(evalForm);
    var el = evalForm.elements;
    var mv = el.mapversion.value.split("@");
    var methods = Array.prototype.filter.call(evalForm.querySelectorAll("input[name=method]"), function (c) { return c.checked; })
      .map(function (c) { return c.value; }).concat(splitMethods(el.more.value));
    var files = Array.prototype.slice.call(el.files.files || []);
    var path = el.query_path ? el.query_path.value.trim() : "";
    if (!mv[0]) return invalid(evalForm, el.mapversion, "Choose a map version.");
    if (!files.length && !path) return invalid(evalForm, el.files, "Choose the query images (or one zip)" + (el.query_path ? ", or give a server-side folder." : "."));
    if (files.length && path) return invalid(evalForm, el.files, "Give either uploaded queries or a server-side folder, not both.");
    if (path && path[0] !== "/") return invalid(evalForm, el.query_path, "The server-side folder must be an absolute path.");
    var zips = files.filter(function (f) { return /\.zip$/i.test(f.name); });
    if (zips.length && files.length > 1) return invalid(evalForm, el.files, "Send either one zip archive or image files, not both.");
    var other = files.filter(function (f) { return !/\.zip$/i.test(f.name) && !IMAGE_EXT.test(f.name); });
    if (other.length) return invalid(evalForm, el.files, "'" + other[0].name + "' is not an image file.");
    var gt = el.ground_truth.files && el.ground_truth.files[0];
    if (!gt && !/^\d+$/.test(el.tolerance.value)) return invalid(evalForm, el.tolerance, "Tolerance: a whole number of frames (0 or more), or give a ground-truth file.");
    if (gt && !/\.json$/i.test(gt.name)) return invalid(evalForm, el.ground_truth, "The ground truth must be a .json file.");
    if (!methods.length) return invalid(evalForm, evalForm.querySelector("input[name=method]"), "Choose at least one method.");
    var bad = methods.filter(function (m) { return !/^[a-z_][a-z0-9_]*(\(.*\))?$/i.test(m) || (m.split("(").length !== m.split(")").length); });
    if (bad.length) return invalid(evalForm, el.more, "Method '" + bad[0] + "' is not of the form name or name(technique, ...).");
    if (!/^\d+$/.test(el.seed.value || "0")) return invalid(evalForm, el.seed, "Seed: a whole number, 0 or more.");
    var body = new FormData();
    body.append("map", mv[0]);
    body.append("version", mv[1]);
    body.append("methods", methods.join(","));
    body.append("seed", el.seed.value || "0");
    if (path) body.append("query_path", path);
    else if (zips.length) body.append("archive", zips[0], zips[0].name);
    else files.forEach(function (f) { body.append("files", f, f.name); });
    if (gt) body.append("ground_truth", gt, gt.name); else body.append("tolerance", el.tolerance.value);
    busy(evalForm, true);
    formStatus(evalForm, "Uploading and checking the queries…");
    var r = await api("POST", "/api/v1/evaluations", body);
    busy(evalForm, false);
    if (!r.ok) { formStatus(evalForm, ""); return invalid(evalForm, null, "Evaluation not started: " + r.error); }
    window.location.assign("/ui/evaluations/" + r.data.job.id);
  });

  function seconds(s) {
    if (s === null || s === undefined || !isFinite(s)) return "–";
    if (s < 60) return s.toFixed(1) + " s";
    var m = Math.floor(s / 60), r = Math.floor(s % 60);
    if (m < 60) return m + " min " + (r < 10 ? "0" : "") + r + " s";
    var h = Math.floor(m / 60); m = m % 60;
    return h + " h " + (m < 10 ? "0" : "") + m + " min";
  }

  /* A remaining-time estimate that does not jump: the whole run's average rate (progress per second
     of run time) gives the raw estimate; the shown one counts down with the clock and moves toward
     the raw one by at most a tenth of itself (plus 2 s) per update. */
  function makeEta() {
    var shown = null, at = null;
    return function (job) {
      var p = job.progress, t = job.run_seconds;
      if (!(p > 0.02) || !t) return shown;
      var raw = t * (1 - p) / p;
      if (shown === null) shown = raw;
      else {
        var expected = Math.max(0, shown - Math.max(0, t - at)), bound = 0.1 * expected + 2;
        shown = expected + Math.max(-bound, Math.min(bound, raw - expected));
      }
      at = t;
      return shown;
    };
  }
  window.vprlocMakeEta = makeEta;  /* for the dashboard's tests */
  var etaOf = makeEta();

  /* Delete buttons: ask, confirm in the page, DELETE through the API; a refusal (409: in use) shows its reason. */
  document.querySelectorAll("[data-delete]").forEach(function (box) {
    var ask = box.querySelector("[data-delete-ask]"), confirm = box.querySelector("[data-delete-confirm]");
    var yes = box.querySelector("[data-delete-yes]"), no = box.querySelector("[data-delete-no]");
    var error = box.querySelector("[data-delete-error]");
    function asking(on) { confirm.hidden = !on; ask.hidden = on; ask.setAttribute("aria-expanded", String(on)); }
    ask.addEventListener("click", function () { error.hidden = true; asking(true); no.focus(); });
    no.addEventListener("click", function () { asking(false); ask.focus(); });
    yes.addEventListener("click", async function () {
      yes.disabled = true;
      var r = await api("DELETE", box.dataset.delete);
      yes.disabled = false;
      if (r.ok) { window.location.assign(box.dataset.next); return; }
      asking(false);
      error.textContent = "Not deleted: " + r.error;
      error.hidden = false;
      ask.focus();
    });
  });

  /* A job's live status. */
  var live = document.getElementById("job-live");
  if (live) (function () {
    var id = live.dataset.jobId, timer = null, last = live.dataset.status;
    function field(name) { return live.querySelector("[data-field=" + name + "]"); }
    var cancel = live.querySelector("[data-cancel]"), actionError = live.querySelector("[data-action-error]");
    function show(job) {
      var pct = Math.round(job.progress * 1000) / 10;
      if (job.status === "succeeded") pct = 100;
      var bar = live.querySelector(".progress");
      bar.setAttribute("aria-valuenow", String(Math.round(pct)));
      bar.querySelector(".bar").style.width = pct + "%";
      var status = field("status");
      status.textContent = job.status;
      status.className = "badge status-" + job.status;
      live.dataset.status = job.status;
      field("percent").textContent = Math.round(pct) + "%";
      field("stage").textContent = job.stage || "–";
      field("elapsed").textContent = seconds(job.run_seconds);
      var eta = "–";
      if (job.status === "running") { var left = etaOf(job); if (left !== null) eta = "about " + seconds(left); }
      else etaOf = makeEta();
      if (job.status === "succeeded") eta = "done";
      field("eta").textContent = eta;
      field("attempts").textContent = job.attempts + " of " + job.max_attempts;
      field("message").textContent = job.message || "";
      var err = field("error"); err.textContent = job.error || ""; err.hidden = !job.error;
      var log = field("log"), atEnd = log.scrollTop + log.clientHeight >= log.scrollHeight - 4;
      if (log.textContent !== job.log_tail) { log.textContent = job.log_tail; if (atEnd) log.scrollTop = log.scrollHeight; }
      cancel.hidden = TERMINAL.indexOf(job.status) >= 0;
      if (job.cancel_requested && !cancel.hidden) { cancel.disabled = true; cancel.textContent = "Cancelling…"; }
    }
    async function finish() {
      try {
        var response = await fetch(live.dataset.fragment, { credentials: "same-origin", redirect: "manual" });
        if (response.ok && response.type !== "opaqueredirect") document.getElementById("job-result").innerHTML = await response.text();
        else { actionError.textContent = "The job has finished; reload the page to see its results (sign in again if asked)."; actionError.hidden = false; }
      } catch (err) { /* the page still shows the status */ }
    }
    async function tick() {
      if (document.hidden) { timer = setTimeout(tick, 1000); return; }
      var r = await api("GET", "/api/v1/jobs/" + id);
      if (r.ok) {
        show(r.data);
        if (TERMINAL.indexOf(r.data.status) >= 0) { if (TERMINAL.indexOf(last) < 0) await finish(); last = r.data.status; return; }
        last = r.data.status;
      } else { actionError.textContent = r.error; actionError.hidden = false; if (r.status === 401 || r.status === 404) return; }
      timer = setTimeout(tick, 1000);
    }
    cancel.addEventListener("click", async function () {
      actionError.hidden = true;
      cancel.disabled = true;
      var r = await api("POST", "/api/v1/jobs/" + id + "/cancel");
      if (!r.ok) { cancel.disabled = false; actionError.textContent = "Cannot cancel: " + r.error; actionError.hidden = false; return; }
      show(r.data);
      clearTimeout(timer); tick();
    });
    if (TERMINAL.indexOf(last) < 0) tick();
  })();

  /* Job tables: the rows of active jobs follow their job. */
  var table = document.querySelector("table[data-live-jobs]");
  if (table) (function () {
    function rows() { return Array.prototype.filter.call(table.querySelectorAll("tr[data-job-row]"), function (tr) {
      var b = tr.querySelector(".badge"); return b && TERMINAL.indexOf(b.textContent.trim()) < 0; }); }
    async function tick() {
      var active = rows();
      if (!active.length) return;
      if (!document.hidden) {
        for (var i = 0; i < active.length && i < 10; i++) {
          var tr = active[i], r = await api("GET", "/api/v1/jobs/" + tr.dataset.jobRow);
          if (!r.ok) continue;
          var cells = tr.querySelectorAll("td"), pct = r.data.status === "succeeded" ? 100 : Math.round(r.data.progress * 100);
          var badge = cells[3].querySelector(".badge"); badge.textContent = r.data.status; badge.className = "badge status-" + r.data.status;
          cells[4].innerHTML = '<span class="mini"><span style="width: ' + pct + '%"></span></span> ' + pct + "%";
          cells[6].textContent = seconds(r.data.run_seconds);
        }
      }
      setTimeout(tick, 2000);
    }
    setTimeout(tick, 2000);
  })();

  /* Robots on a map's trajectory (figures.trajectory_svg draws the same markers; its data-* attributes
     give the projection from world metres to SVG units). */
  var ROBOT_COLORS = ["#b3471d", "#6a3d9a", "#2e7d32", "#8a6d00", "#1f5fa8"], SVGNS = "http://www.w3.org/2000/svg";
  function poseText(p) {
    if (!p) return "-";
    if (p.latitude !== undefined) return p.latitude.toFixed(5) + ", " + p.longitude.toFixed(5);
    return "(" + p.position.x.toFixed(1) + ", " + p.position.y.toFixed(1) + ") m in " + (p.frame_id || "?");
  }
  function svgPoint(svg, p) {
    var d = svg.dataset, x, y, k = Math.PI / 180 * 6371008.8;
    if (p.latitude !== undefined) { x = (p.longitude - +d.lon0) * +d.cos * k; y = (p.latitude - +d.lat0) * k; }
    else { x = p.position.x; y = p.position.y; }
    return [+d.ox + +d.k * (x - +d.minx), +d.oy + +d.k * (+d.maxy - y)];
  }
  function moveRobots(list) {
    document.querySelectorAll("svg[data-trajectory]").forEach(function (svg) {
      var layer = svg.querySelector("g.robots"), seen = {};
      list.forEach(function (s) {
        if (s.map_id !== svg.dataset.map || String(s.map_version) !== svg.dataset.version || !s.estimate) return;
        seen[s.robot_id] = true;
        var at = svgPoint(svg, s.estimate.pose), g = null;
        layer.querySelectorAll("g.robot").forEach(function (el) { if (el.dataset.robot === s.robot_id) g = el; });
        if (!g) {
          var color = ROBOT_COLORS[layer.children.length % ROBOT_COLORS.length];
          g = document.createElementNS(SVGNS, "g"); g.setAttribute("class", "robot"); g.dataset.robot = s.robot_id;
          var c = document.createElementNS(SVGNS, "circle"), t = document.createElementNS(SVGNS, "text");
          c.setAttribute("r", "7"); c.setAttribute("fill", color); c.setAttribute("stroke", "#fff"); c.setAttribute("stroke-width", "2");
          c.appendChild(document.createElementNS(SVGNS, "title"));
          t.setAttribute("font-family", "sans-serif"); t.setAttribute("font-size", "12"); t.setAttribute("font-weight", "bold");
          t.setAttribute("text-anchor", "middle"); t.setAttribute("stroke", "#fff"); t.setAttribute("stroke-width", "3");
          t.setAttribute("paint-order", "stroke"); t.setAttribute("fill", color); t.textContent = s.robot_id;
          g.appendChild(c); g.appendChild(t); layer.appendChild(g);
        }
        var circle = g.querySelector("circle"), label = g.querySelector("text");
        circle.setAttribute("cx", at[0].toFixed(1)); circle.setAttribute("cy", at[1].toFixed(1));
        circle.setAttribute("fill-opacity", s.estimate.reliable ? "1" : "0.45");
        circle.querySelector("title").textContent = s.robot_id + (s.estimate.reliable ? "" : " (not yet reliable)");
        label.setAttribute("x", at[0].toFixed(1)); label.setAttribute("y", (at[1] - 11).toFixed(1));
      });
      layer.querySelectorAll("g.robot").forEach(function (el) { if (!seen[el.dataset.robot]) el.remove(); });
    });
  }

  /* Live sessions. */
  var sessions = document.querySelector("table[data-live-sessions]");
  if (sessions) (function () {
    var body = sessions.querySelector("tbody"), empty = document.querySelector("[data-sessions-empty]");
    var count = document.querySelector("[data-session-count]"), error = document.querySelector("[data-live-error]");
    function cell(tr, text, cls) { var td = document.createElement("td"); td.textContent = text; if (cls) td.className = cls; tr.appendChild(td); }
    async function tick() {
      if (!document.hidden) {
        var r = await api("GET", "/api/v1/sessions");
        if (!r.ok) { error.textContent = r.error; error.hidden = false; if (r.status === 401) return; }
        else {
          error.hidden = true;
          var now = Date.now() / 1000, frag = document.createDocumentFragment();
          r.data.sessions.forEach(function (s) {
            var tr = document.createElement("tr");
            cell(tr, s.robot_id); cell(tr, s.map_id + " v" + s.map_version);
            var td = document.createElement("td"), code = document.createElement("code"); code.textContent = s.method; td.appendChild(code); tr.appendChild(td);
            cell(tr, (s.active || []).join(", "));
            cell(tr, (s.recent || []).map(function (a) { return a.place_name || a.place_index; }).join(", "));
            cell(tr, (s.last_latency_ms || 0).toFixed(1) + " ms", "num");
            cell(tr, String(s.frames), "num"); cell(tr, String(s.dropped_frames), "num");
            cell(tr, Math.max(0, Math.round(now - s.last_seen)) + " s ago");
            cell(tr, s.estimate ? poseText(s.estimate.pose) + (s.estimate.reliable ? "" : " (not yet reliable)") : "-");
            frag.appendChild(tr);
          });
          body.replaceChildren(frag);
          moveRobots(r.data.sessions);
          count.textContent = String(r.data.sessions.length);
          empty.hidden = r.data.sessions.length > 0;
        }
      }
      setTimeout(tick, 1000);
    }
    setTimeout(tick, 1000);
  })();
})();
