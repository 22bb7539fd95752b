// The InTAP study mode (/study): the protocol of the thesis's chapter 5 — a task taught against the clock, an
// incorrect program whose wrong skill is to be spotted (timed), NASA-TLX and ISO 9241-110 as forms. Each step is
// sent to the gui service (op "study"), which checks it, appends it to the results and says so; nothing is
// kept only here. The CSV export is /study.csv.
"use strict";

let cfg = null;
let st = null; // the gui service's latest state (the stored task's length at DONE)
let ws = null;
let reqNo = 0;
const pending = new Map();
let token = null;
const teach = { started: null, timer: null };
const spot = { shownAt: null, wrong: null };

function toast(message, error = false) {
  const t = el("div", { className: "toast" + (error ? " error" : ""), role: error ? "alert" : "status" }, [el("span", { text: message })]);
  t.addEventListener("click", () => t.remove());
  $("toasts").append(t);
  while ($("toasts").children.length > 3) $("toasts").firstChild.remove();
  setTimeout(() => t.remove(), error ? 10000 : 5000);
}
function send(op, fields, onReply, onError) {
  if (!ws || ws.readyState !== WebSocket.OPEN) { toast("Not connected. Wait a moment and try again.", true); if (onError) onError(); return; }
  const req = ++reqNo;
  pending.set(req, { onReply, onError });
  ws.send(JSON.stringify({ op, req, ...fields }));
}
function connect() {
  const q = token ? `?token=${encodeURIComponent(token)}` : "";
  const sock = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws${q}`);
  sock.onopen = () => { $("offline").hidden = true; };
  sock.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "state") { st = msg; return; }
    const cb = msg.req != null ? pending.get(msg.req) : null;
    if (msg.req != null) pending.delete(msg.req);
    if (msg.type === "reply" && cb && cb.onReply) cb.onReply(msg);
    if (msg.type === "error") { toast(msg.message, true); if (cb && cb.onError) cb.onError(msg); }
  };
  sock.onclose = () => { ws = null; $("offline").hidden = false; setTimeout(connect, 1000); };
  ws = sock;
}

// ---- who and what ------------------------------------------------------------------------------------------
function participant() { return $("participant").value.trim(); }
function submit(instrument, values, savedId, said, extra = {}) {
  if (!participant()) { toast("Enter the participant's id first.", true); $("participant").focus(); return false; }
  send("study", { participant: participant(), representation: $("representation").value, instrument, values, ...extra },
    () => { $(savedId).textContent = `Saved for ${participant()}: ${said}`; toast(`Saved: ${said}`); });
  return true;
}
function options(select, entries) {
  select.replaceChildren(...Object.entries(entries).map(([value, text]) => el("option", { value, text })));
}

// ---- 1. teach a task, timed -----------------------------------------------------------------------------
function seconds(since) { return (performance.now() - since) / 1000; }
function onTeachStart() {
  if (!participant()) { toast("Enter the participant's id first.", true); return; }
  teach.started = performance.now();
  $("teach-start").disabled = true;
  $("teach-done").disabled = false;
  teach.timer = setInterval(() => { $("teach-clock").textContent = `${seconds(teach.started).toFixed(1)} s`; }, 100);
}
function onTeachDone() {
  const t = Math.round(seconds(teach.started) * 1000) / 1000;
  clearInterval(teach.timer);
  $("teach-clock").textContent = `${t.toFixed(1)} s`;
  $("teach-start").disabled = false;
  $("teach-done").disabled = true;
  const skills = st ? st.stored : 0;
  submit("teach", { time_s: t, skills }, "teach-saved", `${t.toFixed(1)} s, ${plural(skills, "skill")}`, { task: $("task").value });
}

// ---- 2. the incorrect program ---------------------------------------------------------------------------
function hash(text) { let h = 7; for (const c of text) h = (h * 31 + c.charCodeAt(0)) % 1000003; return h; }
function incorrectProgram() {
  // one skill changed, which one from the participant's id (the same participant sees the same program)
  const program = cfg.study.program.slice();
  const h = hash(participant());
  const at = 1 + (h % (program.length - 2));
  const others = cfg.skills.filter((s) => s !== program[at] && s !== "user");
  program[at] = others[Math.floor(h / 7) % others.length];
  return { program, at };
}
function onSpotShow() {
  if (!participant()) { toast("Enter the participant's id first.", true); return; }
  const { program, at } = incorrectProgram();
  spot.wrong = at;
  const items = [];
  program.forEach((label, i) => {
    if (i) items.push(el("div", { className: "arrow", text: "→", "aria-hidden": "true" }));
    const b = el("button", { className: "node", "data-index": String(i), "data-label": label, "data-status": "final",
      onclick: () => onSpotMark(i) }, [el("span", { className: "kind" }), el("span", { className: "num", text: String(i + 1) }),
      el("span", { className: "name", text: cfg.names[label] || label })]);
    b.firstChild.style.background = cfg.colours[label];
    items.push(b);
  });
  $("spot-graph").replaceChildren(...items);
  $("spot-show").disabled = true;
  spot.shownAt = performance.now(); // after the program is in the page: the time is the participant's
}
function onSpotMark(i) {
  if (spot.shownAt === null) return;
  const t = Math.round(seconds(spot.shownAt) * 1000) / 1000;
  spot.shownAt = null;
  const correct = i === spot.wrong ? 1 : 0;
  for (const b of $("spot-graph").querySelectorAll(".node")) {
    b.disabled = true;
    if (Number(b.dataset.index) === i) b.classList.add("selected");
  }
  $("spot-show").disabled = false;
  submit("spot", { time_s: t, wrong_skill: spot.wrong + 1, marked_skill: i + 1, correct }, "spot-saved",
    `skill ${i + 1} marked after ${t.toFixed(1)} s (${correct ? "right" : `the wrong one was skill ${spot.wrong + 1}`})`);
}

// ---- 3. and 4. the questionnaires -------------------------------------------------------------------------
function tlxForm() {
  const inst = cfg.study.instruments.nasa_tlx;
  $("tlx-form").replaceChildren(...inst.items.map((item) => {
    const out = el("output", { id: `tlx-${item.name}-value`, text: "50" });
    const input = el("input", { type: "range", id: `tlx-${item.name}`, min: String(inst.lo), max: String(inst.hi),
      step: String(inst.step), value: "50", "aria-label": item.title });
    input.addEventListener("input", () => { out.textContent = input.value; });
    return el("div", { className: "scale" }, [
      el("div", { className: "scale-head" }, [el("strong", { text: item.title }), out]),
      el("div", { className: "scale-text", text: item.text }), input,
      el("div", { className: "anchors" }, [el("span", { text: inst.anchors[0] }), el("span", { text: inst.anchors[1] })])]);
  }));
}
function isoForm() {
  const inst = cfg.study.instruments.iso9241_110;
  $("iso-form").replaceChildren(...inst.items.map((item) => {
    const choices = [];
    for (let v = inst.lo; v <= inst.hi; v += inst.step) {
      const id = `iso-${item.name}-${v}`;
      choices.push(el("label", { className: "point", for: id }, [
        el("input", { type: "radio", name: `iso-${item.name}`, id, value: String(v) }), el("span", { text: String(v) })]));
    }
    return el("fieldset", { className: "rating", id: `iso-${item.name}` }, [
      el("legend", { text: item.title }), el("div", { className: "scale-text", text: item.text }),
      el("div", { className: "points" }, choices),
      el("div", { className: "anchors" }, [el("span", { text: `1 ${inst.anchors[0]}` }), el("span", { text: `${inst.hi} ${inst.anchors[1]}` })])]);
  }));
}
function onTlxSubmit() {
  const values = {};
  for (const item of cfg.study.instruments.nasa_tlx.items) values[item.name] = Number($(`tlx-${item.name}`).value);
  submit("nasa_tlx", values, "tlx-saved", Object.values(values).join(", "));
}
function onIsoSubmit() {
  const values = {};
  const missing = [];
  for (const item of cfg.study.instruments.iso9241_110.items) {
    const picked = document.querySelector(`input[name="iso-${item.name}"]:checked`);
    if (picked) values[item.name] = Number(picked.value); else missing.push(item.title);
  }
  if (missing.length) { toast(`Rate every principle first: ${missing.join(", ")}.`, true); return; }
  submit("iso9241_110", values, "iso-saved", Object.values(values).join(", "));
}

// ---- start ---------------------------------------------------------------------------------------------------
async function start() {
  const params = new URLSearchParams(location.search);
  if (params.has("token")) {
    sessionStorage.setItem("intap-token", params.get("token"));
    history.replaceState(null, "", location.pathname);
  }
  token = sessionStorage.getItem("intap-token");
  if (token) $("export").href = `/study.csv?token=${encodeURIComponent(token)}`;
  cfg = await (await fetch("/config.json", { cache: "no-store" })).json();
  options($("representation"), cfg.study.representations);
  options($("task"), Object.fromEntries(Object.keys(cfg.study.tasks).map((k) => [k, k[0].toUpperCase() + k.slice(1)])));
  const showTask = () => { $("task-text").textContent = cfg.study.tasks[$("task").value]; };
  $("task").addEventListener("change", showTask);
  showTask();
  tlxForm();
  isoForm();
  $("teach-start").onclick = onTeachStart;
  $("teach-done").onclick = onTeachDone;
  $("spot-show").onclick = onSpotShow;
  $("tlx-submit").onclick = onTlxSubmit;
  $("iso-submit").onclick = onIsoSubmit;
  connect();
}
window.intapStudy = { get wrong() { return spot.wrong; }, get connected() { return ws !== null && ws.readyState === WebSocket.OPEN; } };
start();
