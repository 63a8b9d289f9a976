// The duplex: the physician's camera and microphone to the bedside robot.
// getUserMedia -> a sendonly WebRTC offer to this viewer (POST /api/visits/{id}/duplex/offer),
// whose physician_client.duplex re-encodes and sends it through the file server to the
// robot. The visit is the one the viewer shows (#main's data-visit); the call is for a
// live visit only (the file server refuses others, and says why).
(() => {
  "use strict";
  const $ = (id) => document.getElementById(id);
  let call = null;  // { pc, media, visit }

  function say(text, error) {
    const s = $("duplex-status");
    s.textContent = text || "";
    s.className = error ? "note error" : "note";
  }

  function iceGathered(pc, limitMs) {
    if (pc.iceGatheringState === "complete") return Promise.resolve();
    return new Promise((resolve) => {
      const done = () => {
        if (pc.iceGatheringState === "complete") {
          pc.removeEventListener("icegatheringstatechange", done);
          resolve();
        }
      };
      pc.addEventListener("icegatheringstatechange", done);
      setTimeout(resolve, limitMs);
    });
  }

  function request(path, method, json) {
    const init = { method, credentials: "same-origin", headers: {} };
    if (json !== undefined) {
      init.body = JSON.stringify(json);
      init.headers["Content-Type"] = "application/json";
    }
    return fetch(new URL(path, location.origin), init);
  }

  async function hangUp(why) {
    const was = call;
    call = null;
    const button = $("duplex");
    button.textContent = "Talk to the bedside";
    button.dataset.state = "idle";
    $("duplex-self").srcObject = null;
    if (!was) return;
    try { was.pc.close(); } catch (_) { /* closed already */ }
    for (const t of was.media.getTracks()) t.stop();
    try { await request(`/api/visits/${was.visit}/duplex`, "DELETE"); } catch (_) { /* gone */ }
    say(why || "call ended");
  }

  async function talk() {
    const visit = $("main").dataset.visit;
    if (!visit) { say("open a visit first", true); return; }
    if (!navigator.mediaDevices || typeof RTCPeerConnection === "undefined") {
      say("this browser has no camera access or no WebRTC", true);
      return;
    }
    const button = $("duplex");
    button.dataset.state = "calling";
    say("asking for the camera and microphone...");
    let media;
    try {
      media = await navigator.mediaDevices.getUserMedia({
        video: { width: { ideal: 640 }, height: { ideal: 360 }, frameRate: { ideal: 15 } },
        audio: true,
      });
    } catch (err) {
      button.dataset.state = "idle";
      say(`no camera or microphone: ${err.message}`, true);
      return;
    }
    const pc = new RTCPeerConnection({ iceServers: [] });
    call = { pc, media, visit };
    for (const track of media.getTracks()) {
      pc.addTransceiver(track, { direction: "sendonly", streams: [media] });
    }
    $("duplex-self").srcObject = media;
    pc.addEventListener("connectionstatechange", () => {
      if (call && call.pc === pc && ["failed", "closed"].includes(pc.connectionState)) {
        hangUp("the call was lost");
      }
    });
    try {
      await pc.setLocalDescription(await pc.createOffer());
      await iceGathered(pc, 3000);
      say("calling the bedside...");
      const r = await request(`/api/visits/${visit}/duplex/offer`, "POST",
        { sdp: pc.localDescription.sdp, type: pc.localDescription.type });
      if (!r.ok) {
        let body = null;
        try { body = await r.json(); } catch (_) { body = null; }
        throw new Error((body && (body.detail || body.title)) || `HTTP ${r.status}`);
      }
      if (!call || call.pc !== pc) return;
      await pc.setRemoteDescription(await r.json());
      button.textContent = "Hang up";
      button.dataset.state = "talking";
      say("talking to the bedside");
    } catch (err) {
      await hangUp(`call refused: ${err.message}`);
      say(`call refused: ${err.message}`, true);
    }
  }

  document.addEventListener("DOMContentLoaded", () => {
    const button = $("duplex");
    if (!button) return;
    button.addEventListener("click", () => (call ? hangUp() : talk()));
    window.addEventListener("beforeunload", () => { if (call) hangUp(); });
  });
})();
