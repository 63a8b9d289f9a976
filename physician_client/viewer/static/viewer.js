// The physician's viewer page. Plain JavaScript, no libraries: it talks only to the local
// app (same origin, cookie set by the one-time link), which relays the hospitals' records.
// Every piece of patient data is written with textContent, never as HTML.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const SVG = "http://www.w3.org/2000/svg";

  const S = {
    hospital: null, patient: null, visit: null, previous: null, man: null, pman: null,
    camera: 1, mode: "side", time: 0, duration: 0, playing: false, playT0: 0, playFrom: 0,
    cur: null, prev: null, wanted: null, loading: false, currentImage: null,
    roi: { points: [], sent: null, mask: null, maskIndex: null, maskPx: 0, poll: null,
           baseIndex: -1, baseWounds: new Set(), arrived: false, woundSeen: false, started: 0 },
    live: { pc: null, active: false, fallback: null, timer: null, stats: null, meter: null, ctx: null },
  };

  class Problem extends Error {
    constructor(status, body) {
      super((body && (body.detail || body.title)) || `HTTP ${status}`);
      this.status = status;
      this.type = body && body.type;
    }
  }

  function el(tag, attrs, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
    for (const c of children) node.append(c);
    return node;
  }

  function svg(tag, attrs, text) {
    const node = document.createElementNS(SVG, tag);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, String(v));
    if (text !== undefined) node.textContent = text;
    return node;
  }

  function banner(text, error) {
    const b = $("banner");
    b.textContent = text || "";
    b.className = error ? "error" : "";
  }

  async function api(path, opts) {
    const o = opts || {};
    const url = new URL(path, location.origin);
    if (S.hospital && !url.searchParams.has("hospital")) url.searchParams.set("hospital", S.hospital);
    const init = { credentials: "same-origin", method: o.method || "GET", headers: {} };
    if (o.json !== undefined) {
      init.method = o.method || "POST";
      init.body = JSON.stringify(o.json);
      init.headers["Content-Type"] = "application/json";
    }
    const r = await fetch(url, init);
    if (!r.ok) {
      let body = null;
      try { body = await r.json(); } catch (_) { body = null; }
      throw new Problem(r.status, body);
    }
    return r;
  }
  const getJSON = async (path, opts) => (await api(path, opts)).json();

  async function bitmap(path) {
    const r = await api(path);
    const blob = await r.blob();
    const image = await createImageBitmap(blob);
    return { image, headers: r.headers };
  }

  // --- manifests -------------------------------------------------------------------------

  const streamOf = (man, cam) => (man && man.streams ? man.streams[`camera-${cam}`] : null);

  function slotAt(st, t) {  // the last frame captured at or before t (seconds)
    let lo = 0, hi = st.t.length - 1;
    if (hi < 0) return -1;
    if (t <= st.t[0]) return 0;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (st.t[mid] <= t) lo = mid; else hi = mid - 1;
    }
    return lo;
  }

  function keyAtOrBefore(st, index) {
    let best = null;
    for (let i = 0; i < st.index.length && st.index[i] <= index; i++) {
      if (st.key[i]) best = st.index[i];
    }
    return best;
  }

  const duration = (st) => (st && st.t.length ? st.t[st.t.length - 1] : 0);

  // --- patients and visits ---------------------------------------------------------------

  async function loadPatients() {
    const ul = $("patients");
    ul.textContent = "";
    ul.append(el("li", { class: "note" }, "loading…"));
    let data;
    try {
      data = await getJSON("/api/patients");
    } catch (err) {
      ul.textContent = "";
      ul.append(el("li", { class: "error", "data-testid": "hospital-error" }, err.message));
      return;
    }
    ul.textContent = "";
    for (const p of data.patients) {
      const li = el("li", { "data-testid": "patient", "data-patient": p.id, "data-hospital": p.hospital },
        el("span", { class: "tag" }, p.hospital), `${p.family_name}, ${p.given_name} `,
        el("span", { class: "note" }, p.identifier));
      li.addEventListener("click", () => openPatient(p, li));
      ul.append(li);
    }
    for (const e of data.errors) {
      ul.append(el("li", { class: "error", "data-testid": "hospital-error", "data-hospital": e.hospital },
        el("span", { class: "tag" }, e.hospital), `unavailable: ${e.error}`));
    }
    if (!data.patients.length && !data.errors.length) {
      ul.append(el("li", { class: "note" }, "no patients in your care"));
    }
  }

  function select(ul, li) {
    for (const other of ul.children) other.classList.remove("selected");
    if (li) li.classList.add("selected");
  }

  async function openPatient(p, li) {
    select($("patients"), li);
    S.hospital = p.hospital;
    S.patient = p;
    const ul = $("visits");
    ul.textContent = "";
    try {
      const data = await getJSON(`/api/patients/${p.id}/visits`);
      for (const v of data.visits) {
        const when = new Date(v.period_start).toLocaleString();
        const item = el("li", { "data-testid": "visit", "data-visit": v.id, "data-status": v.status },
          when, " ", el("span", { class: "tag" }, v.status));
        item.addEventListener("click", () => openVisit(v.id, item));
        ul.append(item);
      }
      if (!data.visits.length) ul.append(el("li", { class: "note" }, "no visits"));
      else await openVisit(data.visits[0].id, ul.children[0]);
    } catch (err) {
      banner(err.message, true);
    }
  }

  async function openVisit(id, li) {
    select($("visits"), li);
    stopPlayback();
    stopLive();
    stopRoiPoll();
    banner("loading the visit…");
    S.cur = S.prev = null;
    S.roi.points = [];
    S.roi.sent = null;
    S.roi.mask = null;
    S.roi.maskIndex = null;
    $("roi-status").textContent = "";
    try {
      S.visit = await getJSON(`/api/visits/${id}`);
      S.man = await getJSON(`/api/visits/${id}/manifest`);
      const prevId = S.visit.previous_visit;
      S.previous = prevId ? await getJSON(`/api/visits/${prevId}`) : null;
      S.pman = prevId ? await getJSON(`/api/visits/${prevId}/manifest`) : null;
    } catch (err) {
      banner(err.message, true);
      return;
    }
    $("main").hidden = false;
    $("main").dataset.visit = id;
    const v = S.visit.visit;
    $("current-caption").textContent = `Current: ${new Date(v.period_start).toLocaleString()} (${v.status})`;
    $("previous-caption").textContent = S.previous
      ? `Previous: ${new Date(S.previous.visit.period_start).toLocaleString()}`
      : "Previous: none";
    renderDistance();
    renderSensors();
    loadComments();
    loadAreas();
    loadProgress();
    loadRadiology();
    updateSlider();
    S.time = 0;
    $("slider").value = "0";
    showAt(0);
    banner("");
    if (v.status === "in-progress" && !document.body.dataset.offline) startLive();
  }

  // --- frames ----------------------------------------------------------------------------

  function updateSlider() {
    const st = streamOf(S.man, S.camera);
    S.duration = duration(st);
    const slider = $("slider");
    slider.max = String(S.duration);
    slider.disabled = !st || S.live.active || S.live.fallback !== null;
  }

  function showAt(t) {
    const st = streamOf(S.man, S.camera);
    $("clock").textContent = `${t.toFixed(1)} s`;
    if (!st || !st.index.length) {
      clearCanvas($("current"), "no frames of this camera yet");
      return;
    }
    const slot = slotAt(st, t);
    const cur = st.index[slot];
    let prev = null;
    const pst = streamOf(S.pman, S.camera);
    if (pst && pst.index.length) prev = pst.index[slotAt(pst, Math.min(t, duration(pst)))];
    S.wanted = { cur, prev, camera: S.camera, mode: S.mode };
    pump();
  }

  async function pump() {
    if (S.loading) return;
    S.loading = true;
    try {
      while (S.wanted) {
        const w = S.wanted;
        S.wanted = null;
        try {
          await draw(w);
        } catch (err) {
          banner(err.message, true);
        }
      }
    } finally {
      S.loading = false;
    }
  }

  function clearCanvas(canvas, text) {
    const ctx = canvas.getContext("2d");
    ctx.fillStyle = "#000";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (text) {
      ctx.fillStyle = "#bbb";
      ctx.font = "16px sans-serif";
      ctx.fillText(text, 16, 32);
    }
    canvas.dataset.ready = "0";
  }

  function paint(canvas, image) {
    if (canvas.width !== image.width || canvas.height !== image.height) {
      canvas.width = image.width;
      canvas.height = image.height;
    }
    canvas.getContext("2d").drawImage(image, 0, 0);
  }

  async function draw(w) {
    const vid = S.visit.visit.id;
    const cam = w.camera;
    if (!S.live.active && (w.cur !== S.cur || cam !== S.drawnCamera)) {
      const { image, headers } = await bitmap(`/api/visits/${vid}/frames/${cam}/${w.cur}`);
      const canvas = $("current");
      paint(canvas, image);
      S.currentImage = image;
      S.cur = w.cur;
      S.drawnCamera = cam;
      canvas.dataset.index = String(w.cur);
      canvas.dataset.capturedAt = headers.get("X-Captured-At") || "";
      canvas.dataset.ready = "1";
      const roi = $("roi");
      if (roi.width !== image.width || roi.height !== image.height) {
        roi.width = image.width;
        roi.height = image.height;
      }
    }
    await showMask(w.cur, cam);
    await drawPrevious(w);
  }

  async function showMask(index, cam) {
    const st = streamOf(S.man, cam);
    const key = st ? keyAtOrBefore(st, index) : null;
    if (key === null) {
      S.roi.mask = null;
      S.roi.maskIndex = null;
      drawRoi();
      return;
    }
    if (key !== S.roi.maskIndex || cam !== S.roi.maskCamera) {
      const got = await maskData(key, cam);
      S.roi.mask = got.overlay;
      S.roi.maskPx = got.count;
      S.roi.maskIndex = key;
      S.roi.maskCamera = cam;
    }
    drawRoi();
  }

  async function maskData(index, cam) {
    const vid = S.visit.visit.id;
    const { image } = await bitmap(`/api/visits/${vid}/frames/${cam}/${index}/roi.png`);
    const off = new OffscreenCanvas(image.width, image.height);
    const ctx = off.getContext("2d");
    ctx.drawImage(image, 0, 0);
    const px = ctx.getImageData(0, 0, image.width, image.height);
    const inside = new Uint8Array(image.width * image.height);
    const overlay = new ImageData(image.width, image.height);
    let count = 0;
    for (let i = 0, j = 0; i < inside.length; i++, j += 4) {
      if (px.data[j] > 127) {
        inside[i] = 1;
        count++;
        overlay.data[j] = 40; overlay.data[j + 1] = 220; overlay.data[j + 2] = 120; overlay.data[j + 3] = 60;
      }
    }
    return { inside, overlay, count, width: image.width, height: image.height };
  }

  async function drawPrevious(w) {
    const canvas = $("previous");
    const note = $("registration");
    if (w.prev === null || !S.previous) {
      clearCanvas(canvas, "no previous visit with this camera");
      note.textContent = "";
      S.prev = null;
      return;
    }
    const vid = S.visit.visit.id;
    const pid = S.previous.visit.id;
    if (w.mode === "side") {
      const { image } = await bitmap(`/api/visits/${pid}/frames/${w.camera}/${w.prev}`);
      paint(canvas, image);
      note.textContent = `previous frame ${w.prev}, as recorded`;
    } else {
      const st = streamOf(S.man, w.camera);
      const pst = streamOf(S.pman, w.camera);
      const roiIndex = keyAtOrBefore(st, S.cur === null ? w.cur : S.cur);
      const prevRoi = keyAtOrBefore(pst, w.prev);
      const q = new URLSearchParams({ previous: pid, previous_index: String(w.prev) });
      if (roiIndex !== null) q.set("roi_index", String(roiIndex));
      if (prevRoi !== null) q.set("previous_roi_index", String(prevRoi));
      const curIndex = S.cur === null ? w.cur : S.cur;
      const { image, headers } = await bitmap(`/api/visits/${vid}/registered/${w.camera}/${curIndex}?${q}`);
      let reg = {};
      try { reg = JSON.parse(headers.get("X-Registration") || "{}"); } catch (_) { reg = {}; }
      compose(canvas, image, w.mode);
      note.textContent = `aligned on the wound (${reg.method}): shift ${fmt(reg.dx, 1)}, ${fmt(reg.dy, 1)} px, scale ${fmt(reg.scale, 3)}`;
      canvas.dataset.registration = JSON.stringify(reg);
    }
    S.prev = w.prev;
    canvas.dataset.index = String(w.prev);
    canvas.dataset.mode = w.mode;
    canvas.dataset.ready = "1";
  }

  function compose(canvas, registered, mode) {
    const current = $("current");
    const width = current.width, height = current.height;
    if (canvas.width !== width || canvas.height !== height) {
      canvas.width = width;
      canvas.height = height;
    }
    const ctx = canvas.getContext("2d");
    if (mode === "registered") {
      ctx.drawImage(registered, 0, 0, width, height);
      return;
    }
    if (mode === "overlay") {
      ctx.globalAlpha = 1;
      ctx.drawImage(current, 0, 0);
      ctx.globalAlpha = 0.5;
      ctx.drawImage(registered, 0, 0, width, height);
      ctx.globalAlpha = 1;
      return;
    }
    // difference: |current - previous|, amplified, on a grey scale
    const a = current.getContext("2d").getImageData(0, 0, width, height);
    ctx.drawImage(registered, 0, 0, width, height);
    const b = ctx.getImageData(0, 0, width, height);
    for (let j = 0; j < a.data.length; j += 4) {
      const d = (Math.abs(a.data[j] - b.data[j]) + Math.abs(a.data[j + 1] - b.data[j + 1]) +
                 Math.abs(a.data[j + 2] - b.data[j + 2]));
      const v = Math.min(255, d);
      b.data[j] = v; b.data[j + 1] = v * 0.6; b.data[j + 2] = 0; b.data[j + 3] = 255;
    }
    ctx.putImageData(b, 0, 0);
  }

  const fmt = (x, digits) => (typeof x === "number" && isFinite(x) ? x.toFixed(digits) : "–");

  // --- playback --------------------------------------------------------------------------

  function stopPlayback() {
    S.playing = false;
    $("play").textContent = "Play";
  }

  function togglePlay() {
    if (S.live.active || S.live.fallback) return;
    if (S.playing) { stopPlayback(); return; }
    S.playing = true;
    $("play").textContent = "Pause";
    S.playFrom = S.time >= S.duration ? 0 : S.time;
    S.playT0 = performance.now();
    const tick = () => {
      if (!S.playing) return;
      const t = S.playFrom + (performance.now() - S.playT0) / 1000;
      S.time = Math.min(t, S.duration);
      $("slider").value = String(S.time);
      showAt(S.time);
      if (t >= S.duration) stopPlayback(); else setTimeout(tick, 40);
    };
    tick();
  }

  // --- the ROI editor --------------------------------------------------------------------

  function drawRoi() {
    const canvas = $("roi");
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (S.roi.mask && S.roi.mask.width === canvas.width && S.roi.mask.height === canvas.height) {
      const off = new OffscreenCanvas(canvas.width, canvas.height);
      off.getContext("2d").putImageData(S.roi.mask, 0, 0);
      ctx.drawImage(off, 0, 0);
    }
    const line = (pts, colour, dash, close) => {
      if (!pts || !pts.length) return;
      ctx.setLineDash(dash);
      ctx.strokeStyle = colour;
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(pts[0][0], pts[0][1]);
      for (const p of pts.slice(1)) ctx.lineTo(p[0], p[1]);
      if (close) ctx.closePath();
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillStyle = colour;
      for (const p of pts) ctx.fillRect(p[0] - 3, p[1] - 3, 6, 6);
    };
    line(S.roi.sent, "#ffd54f", [6, 4], true);
    line(S.roi.points, "#ff5252", [], false);
    canvas.dataset.vertices = String(S.roi.points.length);
  }

  function toPixels(ev) {
    const canvas = $("roi");
    const r = canvas.getBoundingClientRect();
    const x = ((ev.clientX - r.left) * canvas.width) / r.width;
    const y = ((ev.clientY - r.top) * canvas.height) / r.height;
    const clamp = (v, hi) => Math.max(0, Math.min(hi - 1, Math.round(v * 10) / 10));
    return [clamp(x, canvas.width), clamp(y, canvas.height)];
  }

  function roiStatus(text, kind) {
    const s = $("roi-status");
    s.textContent = text;
    s.className = kind || "";
  }

  async function sendRoi() {
    const pts = S.roi.points;
    if (!S.visit) return;
    if (pts.length < 3) {
      roiStatus("click at least 3 points on the current view first", "error");
      return;
    }
    const vid = S.visit.visit.id;
    try {  // what is there before the redraw: later key frames and wound reports are new
      S.man = await getJSON(`/api/visits/${vid}/manifest`);
      S.visit = await getJSON(`/api/visits/${vid}`);
    } catch (err) {
      roiStatus(err.message, "error");
      return;
    }
    const st = streamOf(S.man, S.camera);
    S.roi.baseIndex = st && st.index.length ? st.index[st.index.length - 1] : -1;
    S.roi.baseWounds = new Set((S.visit.wound || []).map((w) => w.id));
    try {
      await api(`/api/visits/${vid}/requests`,
        { json: { what: "roi", stream: `camera-${S.camera}`, polygon: pts } });
    } catch (err) {
      roiStatus(err.status === 409 ? "the robot is not connected to this visit now" : err.message, "error");
      return;
    }
    S.roi.sent = pts.slice();
    S.roi.points = [];
    S.roi.arrived = false;
    S.roi.woundSeen = false;
    S.roi.started = performance.now();
    $("roi-status").dataset.state = "sent";
    roiStatus("ROI sent to the robot; waiting for its new ROI…");
    drawRoi();
    stopRoiPoll();
    S.roi.poll = setInterval(pollRoi, 1000);
  }

  function stopRoiPoll() {
    if (S.roi.poll !== null) clearInterval(S.roi.poll);
    S.roi.poll = null;
  }

  function polygonInside(pts, width, height) {
    const off = new OffscreenCanvas(width, height);
    const ctx = off.getContext("2d");
    ctx.fillStyle = "#fff";
    ctx.beginPath();
    ctx.moveTo(pts[0][0], pts[0][1]);
    for (const p of pts.slice(1)) ctx.lineTo(p[0], p[1]);
    ctx.closePath();
    ctx.fill();
    const data = ctx.getImageData(0, 0, width, height).data;
    const inside = new Uint8Array(width * height);
    for (let i = 0; i < inside.length; i++) inside[i] = data[i * 4 + 3] > 127 ? 1 : 0;
    return inside;
  }

  let polling = false;
  async function pollRoi() {
    if (polling || !S.visit) return;
    polling = true;
    try {
      const vid = S.visit.visit.id;
      const cam = S.camera;
      if (!S.roi.arrived) {
        S.man = await getJSON(`/api/visits/${vid}/manifest`);
        updateSlider();
        const st = streamOf(S.man, cam);
        const keys = [];
        if (st) {
          for (let i = st.index.length - 1; i >= 0 && keys.length < 3; i--) {
            if (st.index[i] <= S.roi.baseIndex) break;
            if (st.key[i]) keys.push(st.index[i]);
          }
        }
        for (const k of keys) {
          const got = await maskData(k, cam);
          if (!got.count) continue;
          const poly = polygonInside(S.roi.sent, got.width, got.height);
          let both = 0, either = 0;
          for (let i = 0; i < poly.length; i++) {
            if (poly[i] && got.inside[i]) both++;
            if (poly[i] || got.inside[i]) either++;
          }
          const iou = either ? both / either : 0;
          if (iou >= 0.5) {
            S.roi.arrived = true;
            S.roi.mask = got.overlay;
            S.roi.maskPx = got.count;
            S.roi.maskIndex = k;
            S.roi.maskCamera = cam;
            S.roi.sent = null;
            drawRoi();
            const area = $("roi-area");
            area.textContent = `${got.count} px`;
            area.dataset.px = String(got.count);
            area.dataset.frame = String(k);
            $("roi-status").dataset.state = "arrived";
            roiStatus(`new ROI in frame ${k}: ${got.count} px (overlap with the drawn polygon ${(iou * 100).toFixed(0)} %)`, "ok");
            break;
          }
        }
      }
      const view = await getJSON(`/api/visits/${vid}`);
      const fresh = (view.wound || []).filter((w) => !S.roi.baseWounds.has(w.id));
      if (fresh.length && !S.roi.woundSeen) {
        S.visit = view;
        const w = latestWound(fresh);
        S.roi.woundSeen = true;
        const area = $("roi-wound");
        area.textContent = `${fmt(w.area_mm2, 1)} mm² (measured ${new Date(w.measured_at).toLocaleTimeString()})`;
        area.dataset.mm2 = String(w.area_mm2);
        loadAreas();
        loadProgress();
      }
      const waited = (performance.now() - S.roi.started) / 1000;
      if ((S.roi.arrived && S.roi.woundSeen) || waited > 180) stopRoiPoll();
      if (!S.roi.arrived && waited > 60) roiStatus("the robot has not sent a new ROI yet…", "error");
    } catch (err) {
      roiStatus(err.message, "error");
    } finally {
      polling = false;
    }
  }

  function latestWound(rows) {
    let best = null;
    for (const w of rows || []) {
      if (typeof w.area_mm2 !== "number") continue;
      if (!best || String(w.measured_at) > String(best.measured_at)) best = w;
    }
    return best;
  }

  // --- live ------------------------------------------------------------------------------

  // One peer connection per live visit: four recvonly video sections (camera-1..4) and one
  // audio section; the answer says which mid carries which stream. The selected camera's
  // picture is also painted into the current view, where the ROI editor draws on it.
  const tile = (cam) => document.querySelector(`.tile[data-camera="${cam}"]`);
  const tileVideo = (cam) => tile(cam).querySelector("video");

  function stopLive() {
    if (S.live.pc) { try { S.live.pc.close(); } catch (_) { /* closed already */ } }
    S.live.pc = null;
    S.live.active = false;
    if (S.live.fallback !== null) clearInterval(S.live.fallback);
    if (S.live.timer !== null) clearTimeout(S.live.timer);
    if (S.live.stats !== null) clearInterval(S.live.stats);
    if (S.live.meter !== null) clearInterval(S.live.meter);
    if (S.live.ctx) S.live.ctx.close().catch(() => undefined);
    S.live.fallback = S.live.timer = S.live.stats = S.live.meter = null;
    S.live.ctx = null;
    for (const cam of [1, 2, 3, 4]) {
      tileVideo(cam).srcObject = null;
      tile(cam).dataset.ready = "0";
    }
    const audio = $("live-audio");
    audio.srcObject = null;
    audio.muted = true;
    $("live-mute").textContent = "Unmute sound";
    $("live-mute").setAttribute("aria-pressed", "false");
    $("live-level").value = 0;
    const st = $("live-audio-status");
    st.textContent = "no sound yet";
    for (const k of ["packets", "level", "energy", "rms"]) delete st.dataset[k];
    $("live").hidden = true;
    $("live-badge").hidden = true;
    $("current").dataset.live = "";
  }

  function iceGathered(pc, limitMs) {
    if (pc.iceGatheringState === "complete") return Promise.resolve();
    return new Promise((resolve) => {
      const done = () => { if (pc.iceGatheringState === "complete") { pc.removeEventListener("icegatheringstatechange", done); resolve(); } };
      pc.addEventListener("icegatheringstatechange", done);
      setTimeout(resolve, limitMs);
    });
  }

  function selectTile() {
    for (const cam of [1, 2, 3, 4]) tile(cam).classList.toggle("selected", cam === S.camera);
  }

  async function liveStats(pc) {
    if (S.live.pc !== pc) return;
    let report;
    try { report = await pc.getStats(); } catch (_) { return; }
    for (const r of report.values()) {
      if (r.type !== "inbound-rtp" || r.kind !== "audio") continue;
      const st = $("live-audio-status");
      st.dataset.packets = String(r.packetsReceived || 0);
      st.dataset.level = String(r.audioLevel || 0);
      st.dataset.energy = String(r.totalAudioEnergy || 0);
      if (!S.live.ctx) $("live-level").value = r.audioLevel || 0;
      const muted = $("live-audio").muted ? " (muted: click Unmute sound)" : "";
      st.textContent = r.packetsReceived ? `sound: ${r.packetsReceived} packets${muted}` : "no sound yet";
    }
  }

  // The level of what plays (WebAudio; an AudioContext runs only after a click).
  function startMeter() {
    const audio = $("live-audio");
    if (S.live.ctx || !audio.srcObject || typeof AudioContext === "undefined") return;
    const ctx = new AudioContext();
    const analyser = ctx.createAnalyser();
    analyser.fftSize = 1024;
    ctx.createMediaStreamSource(audio.srcObject).connect(analyser);
    S.live.ctx = ctx;
    const buf = new Float32Array(analyser.fftSize);
    S.live.meter = setInterval(() => {
      analyser.getFloatTimeDomainData(buf);
      let sum = 0;
      for (const x of buf) sum += x * x;
      const rms = Math.sqrt(sum / buf.length);
      $("live-level").value = Math.min(1, rms * 4);
      const st = $("live-audio-status");
      st.dataset.rms = String(Math.max(rms, Number(st.dataset.rms || 0)));  // the loudest yet
    }, 100);
  }

  function toggleMute() {
    const audio = $("live-audio");
    audio.muted = !audio.muted;
    $("live-mute").textContent = audio.muted ? "Unmute sound" : "Mute sound";
    $("live-mute").setAttribute("aria-pressed", audio.muted ? "false" : "true");
    if (!audio.muted) {
      audio.play().catch(() => undefined);
      startMeter();
    }
  }

  async function startLive() {
    $("live-badge").hidden = false;
    updateSlider();
    const vid = S.visit.visit.id;
    try {
      if (typeof RTCPeerConnection === "undefined") throw new Error("this browser has no WebRTC");
      const pc = new RTCPeerConnection({ iceServers: [] });
      S.live.pc = pc;
      for (let i = 0; i < 4; i++) pc.addTransceiver("video", { direction: "recvonly" });
      pc.addTransceiver("audio", { direction: "recvonly" });
      let streams = {};
      pc.addEventListener("track", (ev) => {
        const which = streams[ev.transceiver.mid];
        const media = new MediaStream([ev.track]);
        if (which === "audio") {
          $("live-audio").srcObject = media;
          $("live-audio").play().catch(() => undefined);
          if (!$("live-audio").muted) startMeter();
        } else if (which && which.startsWith("camera-")) {
          const video = tileVideo(Number(which.slice(7)));
          video.srcObject = media;
          video.play().catch(() => undefined);
        }
      });
      await pc.setLocalDescription(await pc.createOffer());
      await iceGathered(pc, 3000);
      const answer = await getJSON(`/api/visits/${vid}/live/offer`,
        { json: { sdp: pc.localDescription.sdp, type: pc.localDescription.type } });
      if (S.live.pc !== pc) return;  // the visit changed meanwhile
      streams = answer.streams || {};
      $("live").hidden = false;
      selectTile();
      await pc.setRemoteDescription({ sdp: answer.sdp, type: answer.type });
      S.live.stats = setInterval(() => liveStats(pc), 1000);
      const started = performance.now();
      const paintLive = () => {
        if (S.live.pc !== pc) return;
        for (const cam of [1, 2, 3, 4]) {
          const v = tileVideo(cam);
          if (v.readyState >= 2 && v.videoWidth) tile(cam).dataset.ready = "1";
        }
        const video = tileVideo(S.camera);
        if (video.readyState >= 2 && video.videoWidth) {
          if (!S.live.active) {
            S.live.active = true;
            $("current").dataset.live = "video";
            if (S.live.fallback !== null) { clearInterval(S.live.fallback); S.live.fallback = null; }
            updateSlider();
          }
          const canvas = $("current");
          canvas.getContext("2d").drawImage(video, 0, 0, canvas.width, canvas.height);
          canvas.dataset.ready = "1";
          canvas.dataset.camera = String(S.camera);
        } else if (!S.live.active && performance.now() - started > 8000 && S.live.fallback === null) {
          liveFallback("no live picture arrived");
        }
        requestAnimationFrame(paintLive);
      };
      requestAnimationFrame(paintLive);
    } catch (err) {
      liveFallback(err.message);
    }
  }

  function liveFallback(why) {
    if (S.live.fallback !== null) return;
    $("current").dataset.live = "stored";
    banner(`live video unavailable (${why}): showing the latest stored frames`);
    S.live.fallback = setInterval(followLatest, 1500);
    updateSlider();
    followLatest();
  }

  let following = false;
  async function followLatest() {
    if (following || !S.visit) return;
    following = true;
    try {
      S.man = await getJSON(`/api/visits/${S.visit.visit.id}/manifest`);
      updateSlider();
      const st = streamOf(S.man, S.camera);
      if (st && st.index.length) {
        S.time = duration(st);
        $("slider").value = String(S.time);
        showAt(S.time);
      }
    } catch (err) {
      banner(err.message, true);
    } finally {
      following = false;
    }
  }

  // --- panels ----------------------------------------------------------------------------

  function median(xs) {
    const s = xs.slice().sort((a, b) => a - b);
    const n = s.length;
    return n % 2 ? s[(n - 1) / 2] : (s[n / 2 - 1] + s[n / 2]) / 2;
  }

  function distanceOf(view) {
    const rows = ((view && view.distance) || []).filter((d) => typeof d.distance_mm === "number");
    if (!rows.length) return null;
    const lows = rows.filter((d) => d.interval_mm).map((d) => d.interval_mm[0]);
    const highs = rows.filter((d) => d.interval_mm).map((d) => d.interval_mm[1]);
    return { mm: median(rows.map((d) => d.distance_mm)), low: lows.length ? median(lows) : null,
             high: highs.length ? median(highs) : null, confidence: rows[rows.length - 1].confidence,
             n: rows.length };
  }

  function renderDistance() {
    const box = $("distance");
    box.textContent = "";
    const line = (label, view) => {
      const d = distanceOf(view);
      if (!d) return el("div", {}, `${label}: no distance measured`);
      const conf = typeof d.confidence === "number" ? ` at ${(d.confidence * 100).toFixed(0)} %` : "";
      return el("div", { "data-mm": String(d.mm) },
        `${label}: ${fmt(d.mm, 1)} mm, interval [${fmt(d.low, 1)}, ${fmt(d.high, 1)}] mm${conf} (${d.n} measurements)`);
    };
    box.append(line("Current", S.visit));
    if (S.previous) {
      box.append(line("Previous", S.previous));
      const a = distanceOf(S.visit), b = distanceOf(S.previous);
      if (a && b) box.append(el("div", { class: "note" }, `change ${fmt(a.mm - b.mm, 1)} mm`));
    }
  }

  function renderSensors() {
    const body = $("sensor-table").tBodies[0];
    body.textContent = "";
    for (const s of S.visit.sensors || []) {
      body.append(el("tr", {}, el("td", {}, s.code), el("td", {}, `${s.value} ${s.unit || ""}`),
        el("td", {}, new Date(s.measured_at).toLocaleTimeString())));
    }
    if (!(S.visit.sensors || []).length) {
      body.append(el("tr", {}, el("td", { colspan: "3", class: "note" }, "no readings")));
    }
  }

  async function requestSensors() {
    const status = $("sensor-status");
    try {
      await api(`/api/visits/${S.visit.visit.id}/requests`, { json: { what: "sensors" } });
      status.textContent = "asked the robot for its sensors";
      status.className = "ok";
      setTimeout(async () => {
        try {
          S.visit = await getJSON(`/api/visits/${S.visit.visit.id}`);
          renderSensors();
        } catch (_) { /* shown on the next action */ }
      }, 3000);
    } catch (err) {
      status.textContent = err.status === 409 ? "the robot is not connected to this visit now" : err.message;
      status.className = "error";
    }
  }

  async function loadComments() {
    const list = $("comment-list");
    list.textContent = "";
    try {
      const data = await getJSON(`/api/visits/${S.visit.visit.id}/comments`);
      data.comments.forEach((c, i) => {
        const last = i === data.comments.length - 1;
        list.append(el("li", { "data-testid": "comment", "data-version": String(c.version), class: last ? "current" : "" },
          el("span", { class: "note" }, `v${c.version} · ${new Date(c.written_at).toLocaleString()} · `), c.body));
      });
      if (!data.comments.length) list.append(el("li", { class: "note" }, "no comments yet"));
    } catch (err) {
      list.append(el("li", { class: "error" }, err.message));
    }
  }

  async function addComment(ev) {
    ev.preventDefault();
    const text = $("comment-text").value.trim();
    const status = $("comment-status");
    if (!text) return;
    try {
      await api(`/api/visits/${S.visit.visit.id}/comments`, { json: { body: text } });
      $("comment-text").value = "";
      status.textContent = "saved";
      status.className = "ok";
      await loadComments();
    } catch (err) {
      status.textContent = err.message;
      status.className = "error";
    }
  }

  // Visits minutes or hours apart read better in those units than in days.
  function timeUnit(days) {
    return days >= 2 ? { per: 1, name: "days" } : days * 24 >= 2 ? { per: 24, name: "hours" }
      : days * 1440 >= 2 ? { per: 1440, name: "minutes" } : { per: 86400, name: "seconds" };
  }

  async function loadAreas() {
    const plot = $("area-plot");
    try {
      const data = await getJSON(`/api/patients/${S.patient.id}/areas`);
      drawAreas(plot, data);
    } catch (err) {
      plot.textContent = "";
      plot.append(svg("text", { x: 10, y: 20 }, err.message));
    }
  }

  function drawAreas(plot, data) {
    plot.textContent = "";
    const W = 420, H = 220, L = 52, R = 12, T = 18, B = 32;
    const pts = data.points || [];
    const fit = data.fit;
    plot.dataset.points = String(pts.length);
    if (!pts.length) {
      plot.append(svg("text", { x: L, y: H / 2 }, "no wound measurements yet"));
      $("fit").textContent = "";
      return;
    }
    const curve = fit ? fit.curve : [];
    let xmax = Math.max(...pts.map((p) => p.day), ...curve.map((c) => c[0]));
    if (!(xmax > 0)) xmax = 1;
    let ymax = Math.max(...pts.map((p) => p.area_mm2), ...curve.map((c) => c[1])) * 1.1;
    if (!(ymax > 0)) ymax = 1;
    const unit = timeUnit(xmax);
    const x = (d) => L + ((W - L - R) * d) / xmax;
    const y = (a) => H - B - ((H - T - B) * a) / ymax;
    plot.append(svg("line", { class: "axis", x1: L, y1: H - B, x2: W - R, y2: H - B }));
    plot.append(svg("line", { class: "axis", x1: L, y1: T, x2: L, y2: H - B }));
    for (let i = 0; i <= 4; i++) {
      const a = (ymax * i) / 4, d = (xmax * i) / 4;
      plot.append(svg("text", { x: 4, y: y(a) + 3 }, a.toFixed(0)));
      const shown = d * unit.per;
      plot.append(svg("text", { x: x(d) - 8, y: H - B + 14 }, shown < 10 ? shown.toFixed(1) : shown.toFixed(0)));
    }
    plot.append(svg("text", { x: W - R, y: H - 4, "text-anchor": "end" }, `${unit.name} since the first visit`));
    plot.append(svg("text", { x: L + 6, y: T - 6 }, "area, mm²"));
    if (fit && curve.length) {
      const path = curve.map((c, i) => `${i ? "L" : "M"}${x(c[0]).toFixed(1)},${y(c[1]).toFixed(1)}`).join(" ");
      plot.append(svg("path", { class: "fit", d: path, "data-testid": "healing-curve" }));
      if (fit.healed_mm2 < ymax) {
        plot.append(svg("line", { class: "healed", x1: L, x2: W - R, y1: y(fit.healed_mm2), y2: y(fit.healed_mm2) }));
      }
    }
    const currentId = S.visit ? S.visit.visit.id : null;
    for (const p of pts) {
      const c = svg("circle", { class: p.visit === currentId ? "point current" : "point", cx: x(p.day), cy: y(p.area_mm2),
                                r: 5, "data-visit": p.visit, "data-area": p.area_mm2 });
      c.append(svg("title", {}, `${new Date(p.measured_at).toLocaleDateString()}: ${p.area_mm2.toFixed(1)} mm²`));
      plot.append(c);
    }
    const box = $("fit");
    if (fit) {
      const healing = fit.healing_day === null ? "not predicted (not shrinking)"
        : `day ${fmt(fit.healing_day, 0)}` + (fit.healing_interval_days
          ? ` [${fmt(fit.healing_interval_days[0], 0)}, ${fit.healing_interval_days[1] === Infinity || fit.healing_interval_days[1] === null ? "∞" : fmt(fit.healing_interval_days[1], 0)}]` : "");
      box.textContent = `PAR ${fmt(fit.par_pct, 1)} % since the first visit; change ${fmt(fit.change_pct, 1)} % since the previous; healing ${healing}`;
    } else {
      box.textContent = data.fit_error ? `no healing fit: ${data.fit_error}` : "";
    }
  }

  // --- radiology: the patient's images in the hospital's store --------------------------

  async function loadRadiology() {
    const list = $("radiology-list"), status = $("radiology-status");
    list.textContent = "";
    $("radiology-image").hidden = true;
    try {
      const data = await getJSON(`/api/patients/${S.patient.id}/radiology`);
      const items = data.instances || [];
      list.dataset.count = String(items.length);
      status.textContent = items.length ? "" : "no radiology images";
      for (const it of items) {
        const li = document.createElement("li");
        const b = document.createElement("button");
        b.type = "button";
        b.dataset.testid = "radiology-item";
        b.dataset.sop = it.sop_uid;
        const date = it.study_date ? `${it.study_date.slice(0, 4)}-${it.study_date.slice(4, 6)}-${it.study_date.slice(6, 8)}` : "no date";
        b.textContent = `${it.modality || "?"} · ${date} · ${it.study_description || "study"} · #${it.instance_number ?? "–"}`;
        b.addEventListener("click", () => showRadiology(it.sop_uid));
        li.append(b);
        list.append(li);
      }
    } catch (err) {
      list.dataset.count = "0";
      status.textContent = err.message;
    }
  }

  async function showRadiology(sop) {
    const img = $("radiology-image"), status = $("radiology-status");
    try {
      const r = await api(`/api/patients/${S.patient.id}/radiology/${sop}/image.png`);
      const url = URL.createObjectURL(await r.blob());
      img.onload = () => { URL.revokeObjectURL(url); img.dataset.sop = sop; img.dataset.ready = "1"; };
      img.alt = `radiology image ${sop}`;
      img.src = url;
      img.hidden = false;
      status.textContent = "";
    } catch (err) {
      status.textContent = err.message;
    }
  }

  // --- progress from the server's records --------------------------------------------------

  async function loadProgress() {
    const note = $("progress-note");
    try {
      const data = await getJSON(`/api/patients/${S.patient.id}/progress`);
      const rows = data.series || [];
      const current = S.visit ? S.visit.visit.id : null;
      const pts = (f) => rows.map((r) => ({ visit: r.visit, day: r.day, ...f(r) }))
        .filter((p) => typeof p.value === "number" && isFinite(p.value));
      drawSeries($("par-plot"), pts((r) => ({ value: r.change ? r.change.par_pct : 0 })),
                 { label: "PAR, % since the first visit", current });
      drawSeries($("infection-plot"), pts((r) => ({ value: r.infected_area_mm2 || 0,
                                                    tag: r.infection_grade })),
                 { label: "infected area, mm², and infection grade", current });
      drawSeries($("prediction-plot"), pts((r) => {
        const p = r.prediction;
        if (!p || p.healing_day === null || p.healing_day === undefined) return { value: NaN };
        const iv = p.healing_interval_days || null;
        return { value: p.healing_day, low: iv ? iv[0] : null, high: iv ? iv[1] : null };
      }), { label: "predicted healing day, as of each visit", current, whiskers: true });
      const now = data.current;
      note.textContent = !rows.length ? "no wound measurements yet"
        : !now ? "a healing prediction needs two visits with a shrinking wound"
        : now.healing_day === null || now.healing_day === undefined
          ? "as of the latest visit: no healing day predicted (the wound is not shrinking)"
        : `as of the latest visit: healing day ${fmt(now.healing_day, 0)}` +
          (now.healing_interval_days ? ` [${fmt(now.healing_interval_days[0], 0)}, ` +
            `${now.healing_interval_days[1] === null ? "∞" : fmt(now.healing_interval_days[1], 0)}]` : "");
    } catch (err) {
      note.textContent = err.message;
    }
  }

  // One value per visit against days since the first visit; optional interval whiskers
  // (an open upper end drawn to the top) and a tag printed above each point.
  function drawSeries(plot, pts, opts) {
    plot.textContent = "";
    const W = 420, H = 150, L = 52, R = 12, T = 22, B = 26;
    plot.dataset.points = String(pts.length);
    plot.append(svg("text", { x: L, y: 12 }, opts.label));
    if (!pts.length) {
      plot.append(svg("text", { x: L, y: H / 2 }, "no values yet"));
      return;
    }
    let xmax = Math.max(...pts.map((p) => p.day));
    if (!(xmax > 0)) xmax = 1;
    const unit = timeUnit(xmax);
    const ends = pts.flatMap((p) => [p.value, p.low, p.high]).filter((v) => typeof v === "number" && isFinite(v));
    let ymin = Math.min(0, ...ends), ymax = Math.max(...ends);
    if (!(ymax > ymin)) ymax = ymin + 1;
    ymax += (ymax - ymin) * 0.1;
    const x = (d) => L + ((W - L - R) * d) / xmax;
    const y = (v) => H - B - ((H - T - B) * (v - ymin)) / (ymax - ymin);
    plot.append(svg("line", { class: "axis", x1: L, y1: H - B, x2: W - R, y2: H - B }));
    plot.append(svg("line", { class: "axis", x1: L, y1: T, x2: L, y2: H - B }));
    // enough decimals that the three ticks differ (a span of 0.001 needs three)
    const digits = Math.max(0, Math.min(4, Math.ceil(-Math.log10((ymax - ymin) / 2)) + 1));
    for (let i = 0; i <= 2; i++) {
      const v = ymin + ((ymax - ymin) * i) / 2;
      plot.append(svg("text", { x: 4, y: y(v) + 3 }, v.toFixed(digits)));
    }
    plot.append(svg("text", { x: W - R, y: H - 4, "text-anchor": "end" }, `${unit.name} since the first visit`));
    for (let i = 0; i <= 4; i++) {
      const d = (xmax * i) / 4, shown = d * unit.per;
      plot.append(svg("text", { x: x(d) - 8, y: H - B + 12 }, shown < 10 ? shown.toFixed(1) : shown.toFixed(0)));
    }
    if (pts.length > 1) {
      const d = pts.map((p, i) => `${i ? "L" : "M"}${x(p.day).toFixed(1)},${y(p.value).toFixed(1)}`).join(" ");
      plot.append(svg("path", { class: "trend", d }));
    }
    for (const p of pts) {
      if (opts.whiskers && typeof p.low === "number") {
        const top = typeof p.high === "number" && isFinite(p.high) ? y(p.high) : T;
        plot.append(svg("line", { class: "whisker", x1: x(p.day), x2: x(p.day), y1: y(p.low), y2: top }));
      }
      const c = svg("circle", { class: p.visit === opts.current ? "point current" : "point",
                                cx: x(p.day), cy: y(p.value), r: 4, "data-visit": p.visit,
                                "data-value": p.value });
      c.append(svg("title", {}, `${(p.day * unit.per).toFixed(1)} ${unit.name}: ${p.value.toFixed(1)}`));
      plot.append(c);
      if (p.tag !== undefined && p.tag !== null) {
        const right = x(p.day) > W - R - 50;  // near the right edge: the tag on the left
        plot.append(svg("text", { class: "tag", x: x(p.day) + (right ? -6 : 6), y: y(p.value) - 6,
                                  "text-anchor": right ? "end" : "start" }, `grade ${p.tag}`));
      }
    }
  }

  // --- wiring ----------------------------------------------------------------------------

  function wire() {
    $("camera").addEventListener("change", () => {
      S.camera = Number($("camera").value);
      S.cur = null;
      S.roi.points = [];
      drawRoi();
      selectTile();
      if (S.live.pc && !S.live.fallback) {  // the live connection carries all four cameras
        S.live.active = false;  // until the new camera's picture is painted
        updateSlider();
        showAt(Math.min(S.time, S.duration));  // its previous visit and its ROI
        return;
      }
      const live = S.visit && S.visit.visit.status === "in-progress" && !document.body.dataset.offline;
      stopLive();
      updateSlider();
      showAt(Math.min(S.time, S.duration));
      if (live) startLive();
    });
    for (const cam of [1, 2, 3, 4]) {
      tile(cam).addEventListener("click", () => {
        if (S.camera === cam) return;
        $("camera").value = String(cam);
        $("camera").dispatchEvent(new Event("change"));
      });
    }
    $("live-mute").addEventListener("click", toggleMute);
    $("mode").addEventListener("change", () => {
      S.mode = $("mode").value;
      S.prev = null;
      showAt(S.time);
    });
    $("slider").addEventListener("input", () => {
      stopPlayback();
      S.time = Number($("slider").value);
      showAt(S.time);
    });
    $("play").addEventListener("click", togglePlay);
    const roi = $("roi");
    roi.addEventListener("click", (ev) => {
      const p = toPixels(ev);
      const pts = S.roi.points;
      const last = pts[pts.length - 1];
      if (last && Math.hypot(last[0] - p[0], last[1] - p[1]) < 3) return;  // a double-click's clicks
      pts.push(p);
      drawRoi();
    });
    roi.addEventListener("dblclick", (ev) => { ev.preventDefault(); sendRoi(); });
    $("roi-send").addEventListener("click", sendRoi);
    $("roi-clear").addEventListener("click", () => { S.roi.points = []; drawRoi(); });
    $("request-sensors").addEventListener("click", requestSensors);
    $("comment-form").addEventListener("submit", addComment);
    const tools = document.querySelector(".roi-tools");
    tools.append(el("span", { class: "note" }, "ROI area: "), el("span", { id: "roi-area", "data-testid": "roi-area" }, "–"),
      el("span", { class: "note" }, " · recomputed wound area: "), el("span", { id: "roi-wound", "data-testid": "roi-wound" }, "–"));
  }

  // A downloaded visit shown by `telemed physician open`: marked, and nothing offered that
  // would need the hospital (comments, sensors, the robot, live video).
  async function loadSession() {
    let s = null;
    try { s = await getJSON("/api/session"); } catch (_) { return; }
    if (!s || !s.offline) return;
    const o = s.offline;
    document.body.dataset.offline = "1";
    const badge = $("offline-badge");
    badge.hidden = false;
    badge.dataset.visit = o.visit || "";
    const when = o.downloaded_at ? new Date(o.downloaded_at).toLocaleString() : "?";
    badge.after(el("span", { id: "offline-note", "data-testid": "offline-note" },
      `downloaded copy from ${o.hospital}, ${when}: nothing is sent to the hospital`));
    for (const id of ["request-sensors", "comment-text", "roi-send", "roi-clear"]) $(id).disabled = true;
    for (const b of document.querySelectorAll("#comment-form button")) b.disabled = true;
  }

  // A link may name the patient to open (`telemed demo`'s does): #patient=ID. The fragment
  // never reaches the server; it survives the token's redirect.
  async function openLinkedPatient() {
    const want = new URLSearchParams(location.hash.slice(1)).get("patient");
    if (!want) return;
    const li = [...document.querySelectorAll('[data-testid="patient"]')].find((x) => x.dataset.patient === want);
    if (li) li.click();
  }

  wire();
  loadSession();
  loadPatients().then(openLinkedPatient);
})();
