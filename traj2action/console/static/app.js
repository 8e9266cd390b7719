// traj2action console: three pages over the JSON API of traj2action/console/server.py.
"use strict";

const $ = (id) => document.getElementById(id);
let state = null;

async function api(path, body) {
  const opts = body === undefined ? {} : { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const r = await fetch(path, opts);
  const data = await r.json();
  if (!r.ok) throw new Error(data.error || r.statusText);
  return data;
}

function showPage(name) {
  for (const p of document.querySelectorAll(".page")) p.classList.toggle("active", p.id === "page-" + name);
  for (const t of document.querySelectorAll(".tab")) t.classList.toggle("active", t.dataset.page === name);
  if (name === "datasets") loadDatasets();
}

function streams(containerId, source, cameras) {
  const box = $(containerId);
  const have = [...box.querySelectorAll("img")].map((i) => i.dataset.camera).join(",");
  if (have === cameras.join(",")) return;
  box.innerHTML = "";
  for (const cam of cameras) {
    const fig = document.createElement("figure");
    const img = document.createElement("img");
    img.dataset.camera = cam;
    img.id = `${source}-stream-${cam}`;
    img.src = `/stream/${source}/${cam}`;
    fig.appendChild(img);
    const cap = document.createElement("figcaption");
    cap.textContent = cam;
    fig.appendChild(cap);
    box.appendChild(fig);
  }
}

function pct(x) { return x === null || x === undefined ? "-" : (100 * x).toFixed(1); }

function renderRecord(r, cams, rates) {
  if (!r) return;
  $("rec-task").textContent = r.task;
  $("rec-dataset").textContent = r.dataset;
  $("rec-saved").textContent = r.saved;
  $("rec-target").textContent = r.target;
  $("rec-discarded").textContent = r.discarded;
  $("rec-collect").textContent = r.collect_s ?? "-";
  $("rec-reset").textContent = r.reset_s ?? "-";
  $("rec-teleop").textContent = `${r.teleop} (${r.running ? "connected" : "not started"})`;
  $("rec-scripted").textContent = r.scripted_done ? "- operator's motion finished: keep or discard" : "";
  $("rec-error").textContent = r.error || "";
  $("rec-start").disabled = r.collecting;
  $("rec-prompt-set").disabled = r.collecting;
  $("rec-keep").disabled = $("rec-discard").disabled = !r.collecting;
  $("rec-log").innerHTML = r.log.map((e) => `<li>${new Date(e.t * 1000).toLocaleTimeString()} ${e.event}${e.episode !== undefined ? " " + e.episode : ""}</li>`).join("");
  streams("record-cameras", "record", cams);
  const fr = Object.entries(rates).map(([k, v]) => `${k} ${v} fps`).join(", ");
  $("status").textContent = fr ? `preview: ${fr}` : "";
}

function renderEval(e, cams) {
  if (!e) { $("ev-error").textContent = "start the console with --checkpoint to evaluate"; return; }
  $("ev-checkpoint").textContent = e.checkpoint;
  $("ev-task").textContent = e.task;
  $("ev-split").textContent = e.split;
  $("ev-metric").textContent = e.metric;
  $("ev-done").textContent = e.done;
  const s = e.summary;
  $("ev-score").textContent = s ? pct(s.score) + "%" : "-";
  $("ev-ci").textContent = s ? `[${pct(s.score_ci95[0])}, ${pct(s.score_ci95[1])}]` : "";
  $("ev-error").textContent = e.error || "";
  $("ev-start").disabled = e.running || e.current === null;
  const sel = $("ev-config");
  if (sel.options.length !== e.trials.length) {
    sel.innerHTML = e.trials.map((t) => `<option value="${t.config_index}">${t.config_index}</option>`).join("");
  }
  $("ev-table").querySelector("tbody").innerHTML = e.trials.filter((t) => t.row || t.redone.length).map((t) => {
    const r = t.row;
    const res = r ? (r.success ? "success" : "failure") : (e.running && e.current === t.config_index ? "running" : "pending");
    return `<tr data-config="${t.config_index}"><td>${t.config_index}</td><td class="result">${res}</td><td>${r && r.waypoints !== null && r.waypoints !== undefined ? r.waypoints : ""}</td><td>${r && r.stop_reason ? r.stop_reason : ""}</td><td>${t.redone.map((x) => x.reason).join("; ")}</td></tr>`;
  }).join("");
  streams("eval-cameras", "eval", cams);
}

async function refresh() {
  try {
    state = await api("/api/state");
    renderRecord(state.record, state.cameras.record, state.frame_rates.record);
    renderEval(state.evaluate, state.cameras.eval);
  } catch (err) {
    $("status").textContent = "console unreachable: " + err.message;
  }
}

async function act(path, body, errId) {
  try { await api(path, body || {}); $(errId).textContent = ""; } catch (err) { $(errId).textContent = err.message; }
  refresh();
}

// -- datasets
async function loadDatasets() {
  const sel = $("ds-select");
  const list = await api("/api/datasets");
  const current = sel.value;
  sel.innerHTML = list.map((d) => `<option value="${d}">${d}</option>`).join("");
  if (list.includes(current)) sel.value = current;
  if (list.length) loadDataset(sel.value);
}

async function loadDataset(path) {
  const info = await api("/api/dataset?path=" + encodeURIComponent(path));
  const body = $("ds-episodes").querySelector("tbody");
  body.innerHTML = info.episodes.map((e) => `<tr data-episode="${e.episode_index}"><td>${e.episode_index}</td><td>${e.length}</td><td>${(e.tasks || []).join(", ")}</td><td>${e.collect_time_s === null ? "" : e.collect_time_s.toFixed(1)}</td></tr>`).join("");
  for (const row of body.querySelectorAll("tr")) row.onclick = () => showEpisode(info, +row.dataset.episode);
  if (info.episodes.length) showEpisode(info, info.episodes[0].episode_index);
}

async function showEpisode(info, index) {
  for (const r of $("ds-episodes").querySelectorAll("tr")) r.classList.toggle("selected", +r.dataset.episode === index);
  const ep = info.episodes.find((e) => e.episode_index === index);
  const data = await api(`/api/episode?path=${encodeURIComponent(info.root)}&index=${index}`);
  const box = $("ds-videos");
  box.innerHTML = "";
  for (const [cam, v] of Object.entries(ep.videos)) {
    const fig = document.createElement("figure");
    const wrap = document.createElement("div");
    wrap.className = "vwrap";
    const video = document.createElement("video");
    video.id = "ds-video-" + cam.split(".").pop();
    video.muted = true; video.controls = true; video.loop = true; video.autoplay = true;
    video.src = `/files?path=${encodeURIComponent(v.file)}#t=${v.from.toFixed(3)},${v.to.toFixed(3)}`;
    video.addEventListener("timeupdate", () => { if (video.currentTime >= v.to - 0.01) video.currentTime = v.from; });
    wrap.appendChild(video);
    const kp = data.keypoints_2d[cam];
    if (kp) {
      const canvas = document.createElement("canvas");
      canvas.width = 288; canvas.height = 288;
      canvas.className = "keypoints";
      wrap.appendChild(canvas);
      const [h, w] = data.image_shape[cam];
      const draw = () => {
        const k = Math.min(kp.length - 1, Math.max(0, Math.round((video.currentTime - v.from) * data.fps)));
        const ctx = canvas.getContext("2d");
        ctx.clearRect(0, 0, canvas.width, canvas.height);
        ctx.fillStyle = "#ff3b30";
        for (const [u, vv] of kp[k]) { ctx.beginPath(); ctx.arc(u * canvas.width / w, vv * canvas.height / h, 2.5, 0, 6.283); ctx.fill(); }
        requestAnimationFrame(draw);
      };
      requestAnimationFrame(draw);
    }
    fig.appendChild(wrap);
    const cap = document.createElement("figcaption");
    cap.textContent = cam + (kp ? " (hand keypoints)" : "");
    fig.appendChild(cap);
    box.appendChild(fig);
  }
  $("ds-plot").src = `/api/trajectory.png?path=${encodeURIComponent(info.root)}&index=${index}`;
  $("ds-meta").textContent = JSON.stringify({ ...ep, features: info.features, fps: info.fps, embodiment: info.embodiment }, null, 1);
}

// -- wiring
for (const t of document.querySelectorAll(".tab")) t.onclick = () => showPage(t.dataset.page);
$("rec-start").onclick = () => act("/api/record/start", {}, "rec-error");
$("rec-keep").onclick = () => act("/api/record/keep", {}, "rec-error");
$("rec-discard").onclick = () => act("/api/record/discard", {}, "rec-error");
$("rec-reset-btn").onclick = () => act("/api/record/reset", {}, "rec-error");
$("rec-prompt-set").onclick = () => act("/api/record/prompt", { prompt: $("rec-prompt").value }, "rec-error");
const cfgIndex = () => +$("ev-config").value;
$("ev-setup").onclick = () => act("/api/eval/setup", { config_index: cfgIndex() }, "ev-error");
$("ev-start").onclick = () => act("/api/eval/start", {}, "ev-error");
$("ev-success").onclick = () => act("/api/eval/enter", { config_index: cfgIndex(), success: true, waypoints: $("ev-waypoints").value === "" ? null : +$("ev-waypoints").value }, "ev-error");
$("ev-failure").onclick = () => act("/api/eval/enter", { config_index: cfgIndex(), success: false, waypoints: $("ev-waypoints").value === "" ? null : +$("ev-waypoints").value }, "ev-error");
$("ev-redo").onclick = () => act("/api/eval/redo", { config_index: cfgIndex(), reason: $("ev-reason").value }, "ev-error");
$("ev-finish").onclick = async () => {
  try { const r = await api("/api/eval/finish", {}); $("ev-report").textContent = r.report; $("ev-error").textContent = ""; }
  catch (err) { $("ev-error").textContent = err.message; }
};
$("ds-select").onchange = () => loadDataset($("ds-select").value);
showPage(location.hash.replace("#", "") || "record");
refresh();
setInterval(refresh, 500);
