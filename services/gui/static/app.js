// The InTAP tablet page: draws the state the gui service sends over the websocket and sends the person's
// commands back. Modes (thesis chapter 4): menu, teach, execute, edit. The robot's questions (active
// learning) appear under the skill they concern, their answers as buttons. Nothing is fetched from elsewhere.
"use strict";

const MODE_NAMES = { menu: "MENU", teach: "TEACHING", execute: "RUNNING", edit: "EDITING" };
// the badge in execute mode says what the robot is doing now, not only that the page is in that mode
const RUN_NAMES = {
  learning: "STARTING", running: "RUNNING", waiting: "YOUR TURN", done: "FINISHED", error: "ERROR", idle: "STOPPED",
};
// the executor's states while a run is under way (waiting: a User Interaction hands the robot to the person)
const ACTIVE = ["learning", "running", "waiting"];
// the main button ignores taps for this long after it changed to anything but STOP: a tap aimed at STOP that
// lands just after the run ended must not start it again (a change to STOP takes effect at once)
const CHANGE_GUARD_MS = 1500;
const STAGE_WORDS = {
  predicting: "recognising…", preliminary: "may still change", final: "final", executing: "robot is doing this",
};

let cfg = null; // /config.json: skills, names, colours
let st = null; // the latest state from the service
let mode = "menu";
let selected = null; // position of the selected node (stored skills only)
let doomedFrom = null; // while a delete is confirmed: the stored skills from here on are marked
let ws = null;
let reqNo = 0;
const pending = new Map(); // req -> {onReply, onError} callbacks
const answering = new Set(); // ids of the questions whose answer is on its way
let token = null;
let wasRecording = false;
let recorded = false; // a recording ended in teach mode: offer what to do next
let exited = false;
let panelKey = "";
let retryMs = 500;
const sim = { scenario: null, seed: 0, forceful: false };
// what the main button shows: its action (pedal / stop / play), and until when taps are ignored after a change
const mainButton = { action: null, guardUntil: 0, timer: null };
let pressedAction = null; // the action the main button showed when the finger came down on it
// the executor's state when the service answered PLAY, until it changes: the run is starting (its first status
// comes after the answer), so the page does not show the last run's end meanwhile
let startingFrom = null;

// ---- small helpers ------------------------------------------------------------------------------------
function skillName(label) { return cfg.names[label] || label; }
function nodeName(i) { return st && st.nodes[i] ? st.nodes[i].name : "?"; }
function runActive() {
  return Boolean(st) && (startingFrom !== null || ACTIVE.includes(st.executor.state));
}
function busy() { return st && (st.recording || st.teaching || runActive()); }
function sentence(t) { return t ? t[0].toUpperCase() + t.slice(1) : t; }

function toast(message, opts = {}) {
  const t = el("div", { className: "toast" + (opts.error ? " error" : ""), role: opts.error ? "alert" : "status" },
    [el("span", { text: message })]);
  t.addEventListener("click", () => t.remove()); // a tap dismisses it
  if (opts.action) {
    t.append(el("button", { text: opts.action.label, onclick: (ev) => { ev.stopPropagation(); t.remove(); opts.action.run(); } }));
  }
  $("toasts").append(t);
  while ($("toasts").children.length > 3) $("toasts").firstChild.remove();
  setTimeout(() => t.remove(), opts.error ? 10000 : 6000);
}
const undoAction = { label: "UNDO", run: () => send("undo", { ...shownRev(), id: makeId() }, () => toast("Undone.")) };

// ---- the connection -------------------------------------------------------------------------------------
function send(op, fields = {}, onReply = null, onError = null) {
  if (!ws || ws.readyState !== WebSocket.OPEN) {
    toast("Not connected to the robot cell. Wait a moment and try again.", { error: true });
    if (onError) onError(null);
    return;
  }
  const req = ++reqNo;
  if (onReply || onError) pending.set(req, { onReply, onError });
  ws.send(JSON.stringify({ op, req, ...fields }));
}

function connect() {
  const q = token ? `?token=${encodeURIComponent(token)}` : "";
  const sock = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws${q}`);
  let opened = false;
  sock.onopen = () => { opened = true; retryMs = 500; $("offline").hidden = true; };
  sock.onmessage = (ev) => onMessage(JSON.parse(ev.data));
  sock.onclose = async () => {
    ws = null;
    if (exited) return;
    $("offline").hidden = false;
    if (!opened) {
      const r = await fetch(`/auth${q}`, { cache: "no-store" }).catch(() => null);
      if (r && r.status === 401) { askToken(); return; }
    }
    setTimeout(connect, retryMs);
    retryMs = Math.min(retryMs * 2, 5000);
  };
  ws = sock;
}

function onMessage(msg) {
  if (msg.type === "state") { onState(msg); return; }
  const cb = msg.req != null ? pending.get(msg.req) : null;
  if (msg.req != null) pending.delete(msg.req);
  if (msg.type === "reply") { if (cb && cb.onReply) cb.onReply(msg); return; }
  if (msg.type === "error") { toast(msg.message, { error: true }); if (cb && cb.onError) cb.onError(msg); }
  else if (msg.type === "info") toast(msg.message);
}

function onState(s) {
  st = s;
  if (s.recording && !wasRecording) { mode = "teach"; recorded = false; }
  if (!s.recording && wasRecording && mode === "teach") recorded = true;
  wasRecording = s.recording;
  if (s.teaching) mode = "teach";
  if (startingFrom !== null && JSON.stringify(s.executor) !== startingFrom) startingFrom = null;
  if (ACTIVE.includes(s.executor.state)) mode = "execute";
  if (selected !== null && selected >= s.stored) selected = null;
  render();
}

function askToken() {
  dialog("Operator token needed", [
    el("div", { text: "This page controls the robot. Enter the operator token to go on." }),
    el("input", { id: "token-input", className: "token-input", type: "password", autocomplete: "off" }),
  ], [el("button", {
    className: "act primary", text: "CONNECT", onclick: () => {
      token = $("token-input").value.trim();
      sessionStorage.setItem("intap-token", token);
      closeDialog();
      connect();
    },
  })]);
}

// ---- dialogs ---------------------------------------------------------------------------------------------
function dialog(title, body, actions, low = false) {
  $("overlay").classList.toggle("low", low); // low: the task graph stays visible above the dialog
  $("toasts").replaceChildren(); // the dialog is what matters now
  $("dialog-title").textContent = title;
  $("dialog-body").replaceChildren(...body);
  $("dialog-actions").replaceChildren(...actions);
  $("overlay").hidden = false;
}
function closeDialog() {
  $("overlay").hidden = true;
  doomedFrom = null;
  renderGraph();
}
const cancelButton = () => el("button", { className: "act", text: "CANCEL", onclick: closeDialog });

function confirmDialog(title, text, okText, onOk, from = 0) {
  // the skills that would go are marked in the graph while the person decides
  doomedFrom = from;
  renderGraph();
  dialog(title, [el("div", { text })], [cancelButton(),
    el("button", { className: "act danger", id: "confirm-ok", text: okText, onclick: () => { closeDialog(); onOk(); } })],
  true);
}

function skillDialog(title, current, onPick) {
  const grid = el("div", { className: "skill-grid" });
  for (const s of cfg.skills) {
    const b = el("button", { className: "skill-choice" + (s === current ? " current" : ""), "data-skill": s,
      onclick: () => { closeDialog(); onPick(s); } }, [el("span", { className: "kind" }), skillName(s)]);
    b.firstChild.style.background = cfg.colours[s];
    grid.append(b);
  }
  dialog(title, [grid], [cancelButton()]);
}

// ---- the main menu ---------------------------------------------------------------------------------------
function mainAction() {
  // what the main button does now: it is drawn from this, and a tap does what was drawn
  if (mode === "teach") return "pedal";
  if (runActive()) return "stop";
  return "play";
}
function onMainPress() { pressedAction = mainButton.action; }
function onMainRelease() { setTimeout(() => { pressedAction = null; }, 0); } // after the click it ends
function onMainClick() {
  // the action the button showed when the finger came down, not whatever the state is by the time it is lifted:
  // a STOP only ever stops, and a press that saw the button change under it does nothing else
  const shown = mainButton.action;
  const pressed = pressedAction === null ? shown : pressedAction;
  pressedAction = null;
  if (!st) return;
  if (pressed === "stop" || shown === "stop") { stopRobot(); return; }
  if (pressed !== shown || performance.now() < mainButton.guardUntil) return;
  if (shown === "pedal") { send("pedal"); return; }
  if (st.nodes.length === 0) { mode = "teach"; recorded = false; render(); return; }
  play(selected);
}
function stopRobot() { send("stop", {}, () => toast("Stopping the robot.")); }
function play(from) {
  if (st.stored === 0) { toast("The demonstration is still being stored. Wait a moment.", { error: true }); return; }
  const go = () => send("play", { rev: st.rev, from_index: from }, () => {
    mode = "execute";
    selected = null;
    startingFrom = JSON.stringify(st.executor);
    render();
  });
  if (st.executor.state !== "error") { go(); return; }
  // the last run failed: starting again is a decision of its own, with what went wrong in view
  const at = from === null ? 0 : from;
  dialog("Run the task again?", [
    el("div", { className: "run-error", text: sentence(st.executor.message) || "The last run stopped with an error." }),
    el("div", { text: `The robot will start from skill ${at + 1} “${nodeName(at)}”.` })],
  [cancelButton(), el("button", { className: "act primary", id: "confirm-run", text: `▶ RUN FROM SKILL ${at + 1}`,
    onclick: () => { closeDialog(); go(); } })]);
}
function onReload() {
  send("reload", { ...shownRev(), id: makeId() }, (r) => {
    if (r.merged > 0) toast(`Reloaded. ${plural(r.merged, "repeated skill")} merged.`, { action: undoAction });
    else toast("Reloaded. Nothing to merge.");
  });
}
function onEdit() { mode = mode === "edit" ? "menu" : "edit"; render(); }
function onDelete() {
  confirmDialog("Delete the whole task?", `All ${plural(st.stored, "skill")} will be deleted. You can undo this.`,
    "DELETE ALL", () => send("clear", { rev: st.rev, id: makeId() }, () => {
      selected = null;
      toast("The task was deleted.", { action: undoAction });
    }));
}
function onExit() {
  send("exit", {}, (r) => {
    exited = true;
    if (ws) ws.close();
    dialog("Saved", [el("div", { text: `The task (${plural(r.saved, "skill")}) is saved and will be here next time. ` +
      "You can close this page now." })],
    [el("button", { className: "act primary", text: "OPEN AGAIN", onclick: () => location.reload() })]);
  });
}

// ---- the edit bar ----------------------------------------------------------------------------------------
function editArgs(index) { return { index, rev: st.rev, id: makeId() }; }
// the rev of the graph shown, which the store checks (stale_rev once another tablet changed it); none before
// the graph is loaded
function shownRev() { return st && st.rev != null ? { rev: st.rev } : {}; }
function onRelabel() {
  const i = selected;
  const old = st.nodes[i].label;
  const apply = (label) => send("relabel", { ...editArgs(i), label }, () => toast(`Skill ${i + 1} is now ${skillName(label)}.`));
  skillDialog(`Change skill ${i + 1} “${nodeName(i)}” to:`, old, (label) => {
    // a skill is executed by its label: a change of what the robot does is said, and confirmed, first
    if (label === old || cfg.execution[label] === cfg.execution[old]) { apply(label); return; }
    confirmDialog("This changes what the robot does",
      `As ${skillName(label)}, skill ${i + 1} ${cfg.execution[label]}; as ${skillName(old)} it ${cfg.execution[old]}. ` +
      "The taught path stays. You can undo this.", "CHANGE", () => apply(label), st.stored);
  });
}
// a skill's parameters (issue 21): what shapes its execution; set by hand they replace what was learned, and an
// inserted skill runs from them alone. The store checks each value and says why it refuses one.
function paramText(p, v) {
  if (v === undefined || v === null) return "";
  return Array.isArray(v) ? v.map((x) => String(+x.toFixed(4))).join(", ") : String(v);
}
function paramValue(p, text) {
  const t = text.trim();
  if (t === "") return null;
  if (p.kind === "number") return Number(t);
  return t.replace(/[\[\]]/g, "").split(/[\s,;]+/).filter(Boolean).map(Number);
}
function onParams() {
  const i = selected;
  const node = st.nodes[i];
  const specs = cfg.parameters[node.label] || [];
  const inputs = new Map();
  const rows = specs.map((p) => {
    const range = p.direction ? "a direction x, y, z" : p.kind === "number" ? `${p.lo}..${p.hi} ${p.unit}` : `x, y, z in ${p.unit}`;
    const input = el("input", { className: "param-input", id: `param-${p.name}`, value: paramText(p, node.params[p.name]),
      placeholder: node.stored && node.demo_id !== "manual" ? "as taught" : "not set", inputMode: p.kind === "number" ? "decimal" : "text",
      "aria-label": `${p.name} (${range})` });
    inputs.set(p.name, input);
    return el("label", { className: "param-row" }, [
      el("span", { className: "param-name", text: p.name }), input,
      el("span", { className: "param-help", text: `${range}: ${p.text}` })]);
  });
  const save = () => {
    const changes = specs.filter((p) => paramText(p, node.params[p.name]) !== inputs.get(p.name).value.trim());
    closeDialog();
    if (!changes.length) return;
    // one edit after the other, each at the revision the one before made (the store checks it)
    const next = (k, rev) => {
      if (k === changes.length) {
        toast(`Skill ${i + 1}: ${changes.map((c) => c.name).join(", ")} set.`, { action: undoAction });
        return;
      }
      const p = changes[k];
      send("set", { index: i, rev, id: makeId(), name: p.name, value: paramValue(p, inputs.get(p.name).value) },
        (r) => next(k + 1, r.rev));
    };
    next(0, st.rev);
  };
  const body = specs.length ? [el("div", { className: "param-note",
    text: "Empty: as taught (an inserted skill needs them). The robot side's limits apply on top." }), ...rows]
    : [el("div", { text: `${skillName(node.label)} has no parameters.` })];
  dialog(`Parameters of skill ${i + 1} “${nodeName(i)}”`, body,
    [cancelButton(), el("button", { className: "act primary", id: "params-save", text: "SAVE", onclick: save })]);
}
function onInsert(after) {
  const i = selected === null ? st.stored : selected + (after ? 1 : 0);
  const where = selected === null ? "at the end" : `${after ? "after" : "before"} skill ${selected + 1}`;
  skillDialog(`Insert a skill ${where}:`, null, (label) => send("insert", { ...editArgs(i), label }, () => {
    selected = i;
    toast(`${skillName(label)} inserted as skill ${i + 1}.`, { action: undoAction });
  }));
}
function onRemove() {
  const i = selected;
  send("remove", editArgs(i), () => { selected = null; toast(`Skill ${i + 1} removed.`, { action: undoAction }); });
}
function onDeleteFrom() {
  const i = selected;
  const after = st.stored - i - 1;
  confirmDialog(`Delete from skill ${i + 1} to the end?`,
    `Skill ${i + 1} “${nodeName(i)}”${after ? ` and the ${plural(after, "skill")} after it` : ""} will be deleted. ` +
    "You can undo this.", "DELETE", () => send("delete_from", editArgs(i), () => {
      selected = null;
      toast(`Deleted from skill ${i + 1} on.`, { action: undoAction });
    }), i);
}

// ---- the robot's questions ---------------------------------------------------------------------------------
function percent(score) { return `${Math.round(100 * score)} %`; }
function answerSaid(r) {
  const at = r.node === null ? "The skill" : `Skill ${r.node + 1}`;
  if (r.kind === "label") return `${at} is now ${r.name}.`;
  return r.choice === "merge" ? `${at} was merged.` : `${at} is kept as it is.`;
}
function onAnswer(q, choice) {
  answering.add(q.id);
  renderGraph();
  const done = () => { answering.delete(q.id); renderGraph(); };
  send("answer", { question: q.id, choice, id: makeId() }, (r) => {
    done();
    toast(`Thank you. ${answerSaid(r)}`, { action: undoAction });
  }, done);
}
function questionCard(q) {
  const locked = answering.has(q.id) || runActive();
  const choices = q.choices.map((c) => {
    const b = el("button", { className: "choice", "data-choice": c.choice, onclick: () => onAnswer(q, c.choice) },
      [el("span", { className: "choice-name", text: c.name })]);
    if (q.kind === "label" && c.score !== null) {
      b.append(el("span", { className: "choice-score", text: percent(c.score) }));
      const p = Math.round(100 * Math.max(0, Math.min(1, c.score)));
      b.style.background = `linear-gradient(90deg, var(--ask) ${p}%, #e3e7ec ${p}%) bottom / 100% 7px no-repeat, #fff`;
    }
    if (q.kind === "merge") b.classList.add(c.choice);
    b.disabled = locked;
    return b;
  });
  return el("div", { className: `question ${q.kind}` + (answering.has(q.id) ? " sending" : ""), "data-question": q.id,
    role: "group", "aria-label": `question: ${q.text}` }, [
    el("div", { className: "question-head", text: answering.has(q.id) ? "Sending your answer…" : "The robot asks" }),
    el("div", { className: "question-text", text: q.text }), el("div", { className: "choices" }, choices)]);
}
function questionHint() {
  const n = st ? st.questions.length : 0;
  if (!n || mode === "execute" || (st && st.recording)) return "";
  return n === 1 ? " The robot has a question: tap an answer under the skill marked ?."
    : ` The robot has ${n} questions: tap an answer under each skill marked ?.`;
}

// ---- drawing ---------------------------------------------------------------------------------------------
function render() {
  document.body.dataset.mode = mode;
  document.body.dataset.run = startingFrom !== null ? "learning" : st ? st.executor.state : "";
  const run = startingFrom !== null ? "learning" : st && st.executor.state;
  $("mode-badge").textContent = mode === "execute" && st ? RUN_NAMES[run] : MODE_NAMES[mode];
  $("rec-badge").hidden = !(st && st.recording);
  renderMenu();
  renderWarnings();
  renderPanel();
  renderEditbar();
  renderGraph();
  renderTimeline();
}

function renderMenu() {
  const play = $("btn-play");
  const action = mainAction();
  let text = "PLAY", icon = "M7 4l13 8-13 8z", cls = "";
  if (action === "pedal") {
    cls = "record";
    if (st && st.recording) { text = "STOP REC"; icon = "M6 6h12v12H6z"; } else { text = "RECORD"; icon = "M12 4a8 8 0 1 0 0 16a8 8 0 1 0 0-16z"; }
  } else if (action === "stop") { text = "STOP"; icon = "M6 6h12v12H6z"; cls = "stop"; }
  if (action !== mainButton.action) {
    if (mainButton.action !== null && action !== "stop") {
      mainButton.guardUntil = performance.now() + CHANGE_GUARD_MS;
      clearTimeout(mainButton.timer);
      mainButton.timer = setTimeout(renderMenu, CHANGE_GUARD_MS + 20);
    }
    if (action === "stop") mainButton.guardUntil = 0;
    mainButton.action = action;
  }
  $("play-text").textContent = text;
  $("play-icon").setAttribute("d", icon);
  play.className = "tool " + cls;
  play.dataset.action = action;
  play.setAttribute("aria-label", text.toLowerCase());
  const guarded = performance.now() < mainButton.guardUntil;
  play.disabled = !st || Boolean(st.teaching) || guarded;
  $("btn-edit").classList.toggle("on", mode === "edit");
  $("btn-edit").disabled = !st || busy() || st.rev === null;
  $("btn-teach").disabled = !st || busy() || mode === "teach";
  $("btn-teach").classList.toggle("on", mode === "teach");
  $("btn-reload").disabled = !st || busy();
  $("btn-delete").disabled = !st || busy() || st.stored === 0;
  $("btn-exit").disabled = !st;
}

function renderWarnings() {
  const w = [];
  if (st) {
    const sv = st.services;
    if (!sv["graph-store"]) w.push("The task store is not running: the task cannot be loaded, changed or saved.");
    if (mode === "teach" && !sv.segmenter) w.push("Skill recognition is not running: a demonstration will not show up as skills.");
    if ((mode === "execute" || (mode === "menu" && st.stored > 0)) && !sv.executor) w.push("The robot program runner is not running: the robot cannot execute the task.");
    if (st.demo_warnings) for (const t of st.demo_warnings.warnings) w.push("The last demonstration: " + t);
    // out of execute mode (the person went to the menu, or opened the page after the run failed) the error
    // stays in view until the next run
    if (st.executor.state === "error" && mode !== "execute") {
      w.push("The last run stopped: " + (sentence(st.executor.message) || "something went wrong."));
    }
  }
  const notes = w.map((t) => el("div", { text: "⚠ " + t }));
  if (st && st.run_warnings.length) {
    // what the robot does differently from what was taught (e.g. a force held to a limit): during and after the run
    const head = runActive() ? "The robot does this differently from what was taught:" : "The last run differed from what was taught:";
    notes.push(el("div", { className: "run-warnings", role: "note" }, [el("strong", { text: "⚠ " + head }),
      el("ul", {}, st.run_warnings.map((t) => el("li", { text: sentence(t) })))]));
  }
  $("warnings").replaceChildren(...notes);
}

function panelParts() {
  // -> [headline, explanation, [buttons], style] for the current mode (style "error": what went wrong, in red)
  if (!st) return ["Connecting to the robot cell…", "", []];
  const ex = st.executor;
  const n = st.stored;
  if (mode === "teach") {
    if (st.teaching) return [`The simulated person is demonstrating “${st.teaching.scenario}”…`, "Watch the skills appear below.", []];
    if (st.recording) return ["Recording: guide the robot by hand.", "Press the teach pedal again, or tap STOP RECORDING, when you are done.",
      [el("button", { className: "act record", id: "stop-rec", text: "■ STOP RECORDING", onclick: () => send("pedal") })]];
    if (recorded) {
      return ["Demonstration recorded.", ex.state === "learning" ? "The robot is learning the task…" : `The task has ${plural(n, "skill")}. What next?`, [
        el("button", { className: "act primary", text: "▶ WATCH THE ROBOT", onclick: () => play(null) }),
        el("button", { className: "act", text: "✎ EDIT THE TASK", onclick: () => { mode = "edit"; render(); } }),
        el("button", { className: "act", text: "● TEACH MORE", onclick: () => { recorded = false; render(); } }),
        el("button", { className: "act", text: "MENU", onclick: () => { mode = "menu"; render(); } })]];
    }
    const buttons = [el("button", { className: "act record", id: "start-rec", text: "● RECORD", onclick: () => send("pedal") })];
    if (st.scenarios.length) buttons.push(simBox());
    buttons.push(el("button", { className: "act", text: "MENU", onclick: () => { mode = "menu"; render(); } }));
    return [n ? "Teach more: the new skills are added at the end." : "Teach the robot a task.",
      "Press the teach pedal by the robot, or tap RECORD, then guide the robot by hand.", buttons];
  }
  if (mode === "execute") {
    const menu = el("button", { className: "act", text: "MENU", onclick: () => { mode = "menu"; render(); } });
    const stop = el("button", { className: "act danger", id: "stop-run", text: "■ STOP", onclick: stopRobot });
    if (startingFrom !== null) return ["Starting the robot…", "Tap STOP to cancel.", [stop, menu]];
    if (ex.state === "running") {
      return [`The robot is doing skill ${ex.skill_index + 1} of ${n}: ${nodeName(ex.skill_index)}.`, "Tap STOP to stop the robot.", [stop]];
    }
    if (ex.state === "waiting") {
      // a User Interaction: the robot holds softly for the person; CONTINUE (or the teach pedal) says done
      const go = el("button", { className: "act primary continue", id: "continue-run", text: "✓ CONTINUE",
        onclick: () => send("continue", {}, () => toast("The robot goes on.")) });
      return [`Your turn: skill ${ex.skill_index + 1} of ${n}, ${nodeName(ex.skill_index)}.`,
        sentence(ex.message) || "The robot holds softly. Guide it by hand, then tap CONTINUE or press the teach pedal.",
        [go, stop], "waiting"];
    }
    if (ex.state === "done") {
      return ["Finished.", "The robot stays where the last skill ended. You can teach more from here.", [
        el("button", { className: "act record", text: "● TEACH MORE", onclick: () => { mode = "teach"; recorded = false; render(); } }), menu]];
    }
    if (ex.state === "error") {
      const at = ex.skill_index >= 0 ? ` during skill ${ex.skill_index + 1}` : "";
      return [`The robot stopped${at}: something went wrong.`, sentence(ex.message) || "Something went wrong while executing.", [menu], "error"];
    }
    if (ex.state === "learning") return ["The robot is learning the task…", "It starts when it has learned every skill. Tap STOP to cancel.", [stop, menu]];
    if (ex.message) return ["The robot stopped.", sentence(ex.message), [menu]];
    return ["Starting the robot…", "", [menu]];
  }
  if (mode === "edit") {
    if (n === 0) return ["Edit: the task is empty.", "Tap INSERT AFTER to add a skill by hand.", []];
    if (selected === null) return ["Edit: tap a skill to select it.", "Then change it, insert next to it, remove it, or delete from it to the end.", []];
    return [`Skill ${selected + 1} “${nodeName(selected)}” selected.`, "Choose what to do with it below, or tap another skill.", []];
  }
  if (st.rev === null) return ["The task is not loaded.", "The task store is not answering.", []];
  if (st.nodes.length === 0) return ["No task yet.", "Tap TEACH (or PLAY) to teach the robot a task.", []];
  if (n === 0) return ["The demonstration is being stored…", "", []];
  const learning = ex.state === "learning" ? " The robot is still learning the task." : "";
  if (selected !== null) {
    return [`Start from skill ${selected + 1}: ${nodeName(selected)}.`, "Tap PLAY to run the task from this skill." + learning,
      [el("button", { className: "act", text: "UNSELECT", onclick: () => { selected = null; render(); } })]];
  }
  return [`Task of ${plural(n, "skill")}.`, "Tap PLAY to run it, or tap a skill first to start from there. TEACH adds to it, EDIT changes it." + learning, []];
}

function simBox() {
  if (!sim.scenario || !st.scenarios.some((s) => s.name === sim.scenario)) sim.scenario = st.scenarios[0].name;
  const select = el("select", { id: "sim-scenario", "aria-label": "demonstration" });
  for (const s of st.scenarios) {
    const o = el("option", { value: s.name, text: s.name, title: s.description });
    if (s.name === sim.scenario) o.selected = true;
    select.append(o);
  }
  select.addEventListener("change", () => { sim.scenario = select.value; });
  const seed = el("input", { id: "sim-seed", type: "number", min: "0", value: String(sim.seed), "aria-label": "seed" });
  seed.addEventListener("change", () => { sim.seed = Math.max(0, parseInt(seed.value, 10) || 0); });
  // the teacher knob forceful_setdown: every set-down pushed into the table (a surplus Press before the Place)
  const forceful = el("input", { id: "sim-forceful", type: "checkbox", title: "pushes every set-down into the table" });
  forceful.checked = sim.forceful;
  forceful.addEventListener("change", () => { sim.forceful = forceful.checked; });
  const go = () => send("demonstrate", sim.forceful ? { scenario: sim.scenario, seed: sim.seed, forceful_setdown: 1.0 }
    : { scenario: sim.scenario, seed: sim.seed });
  return el("div", { className: "sim" }, [el("label", { text: "Simulated person:" }), select, el("label", { text: "seed" }), seed,
    el("label", { className: "check" }, [forceful, document.createTextNode("forceful set-downs")]),
    el("button", { className: "act primary", id: "sim-go", text: "DEMONSTRATE", onclick: go })]);
}

function renderPanel() {
  const [headline, text, , style = ""] = panelParts();
  const hint = questionHint();
  const key = JSON.stringify([mode, headline, text, style, hint, recorded, st && st.scenarios.length, selected]);
  if (key === panelKey) return; // keep the person's open menus and inputs as they are
  panelKey = key;
  const [, , buttons] = panelParts();
  $("panel").className = style;
  const said = style === "error" ? el("span", { className: "message", id: "run-message", text }) : text;
  $("panel-text").replaceChildren(el("span", { className: "big", text: headline }), said,
    ...(hint ? [el("span", { className: "hint", text: hint })] : []));
  $("panel-actions").replaceChildren(...buttons);
}

function renderEditbar() {
  $("editbar").hidden = mode !== "edit";
  const has = selected !== null;
  for (const id of ["ed-relabel", "ed-params", "ed-insert-before", "ed-remove", "ed-delete-from"]) $(id).disabled = !has;
  $("ed-insert-after").textContent = has ? "INSERT AFTER" : "ADD AT END";
}

function renderGraph() {
  const g = $("graph");
  if (!st || st.nodes.length === 0) {
    g.replaceChildren(el("div", { className: "empty", text: st ? "The task graph is empty." : "" }));
    return;
  }
  const asked = new Map(); // node position -> its open questions
  const elsewhere = [];
  for (const q of st.questions) {
    if (q.node === null) elsewhere.push(q);
    else asked.set(q.node, [...(asked.get(q.node) || []), q]);
  }
  const items = [];
  for (const node of st.nodes) {
    if (items.length) items.push(el("div", { className: "arrow", text: "→", "aria-hidden": "true" }));
    const questions = asked.get(node.index) || [];
    const b = el("button", {
      className: "node" + (node.index === selected ? " selected" : "") + (questions.length ? " asked" : "") +
        (doomedFrom !== null && node.stored && node.index >= doomedFrom ? " doomed" : ""), "data-status": node.status,
      "data-label": node.label, "data-index": String(node.index), "aria-pressed": String(node.index === selected),
      onclick: () => onNode(node),
    }, [el("span", { className: "kind" }), el("span", { className: "num", text: String(node.index + 1) }),
      el("span", { className: "name", text: node.name }), el("span", { className: "stage", text: STAGE_WORDS[node.status] })]);
    b.firstChild.style.background = cfg.colours[node.label];
    if (questions.length) b.append(el("span", { className: "badge", text: "?", "aria-label": "the robot asks about this skill" }));
    items.push(questions.length ? el("div", { className: "stop" }, [b, ...questions.map(questionCard)]) : b);
  }
  if (elsewhere.length) {
    items.push(el("div", { className: "elsewhere" }, [
      el("div", { className: "elsewhere-title", text: "Questions about skills not shown here" }), ...elsewhere.map(questionCard)]));
  }
  g.replaceChildren(...items);
}

// ---- the time-line view (TBTG, issue 24): the same demonstration as keyframes, beside the skill graph ----------
const WHY_WORDS = { start: "start", end: "end", path: "path turns", rotation: "tool turns", gripper: "gripper" };
const timeline = { open: sessionStorage.getItem("intap-timeline") === "1", data: null, asked: "", error: "" };
function tolerances() {
  return { position_tol: Number($("tl-position").value) / 1000, rotation_tol: Number($("tl-rotation").value) * Math.PI / 180 };
}
function currentDemo() {
  // the demonstration of the last stored skill that came from one (an inserted skill has none)
  for (let i = st.stored - 1; i >= 0; i--) if (st.nodes[i].demo_id !== "manual") return st.nodes[i].demo_id;
  return null;
}
function askTimeline() {
  const demo = currentDemo();
  const tol = tolerances();
  const key = JSON.stringify([demo, st.rev, tol]);
  if (key === timeline.asked) return;
  timeline.asked = key;
  const mine = () => timeline.asked === key; // a later question (a new tolerance, a new graph) wins
  send("keyframes", { demo_id: demo, ...tol }, (r) => {
    if (mine()) { timeline.data = r; timeline.error = ""; renderTimeline(); }
  }, (e) => {
    if (mine()) { timeline.data = null; timeline.error = e ? e.message : "Not connected."; renderTimeline(); }
  });
}
function showTolerances() {
  $("tl-position-value").textContent = `${$("tl-position").value} mm`;
  $("tl-rotation-value").textContent = `${$("tl-rotation").value}°`;
}
function skillAt(d, t) { return d.skills.find((s) => s.t_start <= t && t <= s.t_end) || null; }
function renderTimeline() {
  const demo = st && st.stored > 0 && (mode === "menu" || mode === "edit") ? currentDemo() : null;
  $("timeline").hidden = demo === null;
  if (demo === null) return;
  $("tl-body").hidden = !timeline.open;
  $("btn-timeline").textContent = timeline.open ? "HIDE TIME LINE" : "SHOW TIME LINE";
  $("btn-timeline").setAttribute("aria-expanded", String(timeline.open));
  showTolerances();
  const d = timeline.open && timeline.data && timeline.data.demo_id === demo ? timeline.data : null;
  const skills = d ? d.skills.length : st.nodes.filter((n) => n.stored && n.demo_id === demo).length;
  $("tl-counts").replaceChildren(el("span", { className: "tl-title", text: `The same demonstration, two ways: ${demo}` }),
    el("span", { className: "count", id: "tl-skill-count", "data-n": String(skills), text: `Skill graph: ${plural(skills, "skill")}` }),
    el("span", { className: "count", id: "tl-keyframe-count", "data-n": d ? String(d.keyframes.length) : "",
      text: `Time line: ${d ? plural(d.keyframes.length, "keyframe") : timeline.open ? "…" : "keyframes"}` }));
  if (!timeline.open) return;
  askTimeline();
  if (!d) {
    $("tl-track").replaceChildren();
    $("tl-nodes").replaceChildren(el("div", { className: "empty", text: timeline.error || "Loading the time line…" }));
    return;
  }
  const span = Math.max(1e-6, d.t_end - d.t_start);
  const at = (t) => `${(100 * (t - d.t_start) / span).toFixed(3)}%`;
  const bars = d.skills.map((s) => {
    const b = el("div", { className: "tl-skill", title: `skill ${s.index + 1} ${skillName(s.label)}`, text: String(s.index + 1) });
    b.style.left = at(Math.max(d.t_start, s.t_start));
    b.style.width = `${(100 * (Math.min(d.t_end, s.t_end) - Math.max(d.t_start, s.t_start)) / span).toFixed(3)}%`;
    b.style.background = cfg.colours[s.label];
    return b;
  });
  const ticks = d.keyframes.map((k) => {
    const t = el("div", { className: "tl-tick", "data-why": k.why });
    t.style.left = at(k.t);
    return t;
  });
  $("tl-track").replaceChildren(...bars, ...ticks, el("span", { className: "tl-t0", text: "0 s" }),
    el("span", { className: "tl-t1", text: `${span.toFixed(1)} s` }));
  $("tl-nodes").replaceChildren(...d.keyframes.map((k, i) => {
    const s = skillAt(d, k.t);
    const n = el("div", { className: "keyframe", "data-why": k.why, "data-index": String(i),
      title: s ? `during skill ${s.index + 1} ${skillName(s.label)}` : "" }, [
      el("span", { className: "kind" }), el("span", { className: "num", text: `K${i + 1}` }),
      el("span", { className: "t", text: `${(k.t - d.t_start).toFixed(1)} s` }),
      el("span", { className: "why", text: WHY_WORDS[k.why] || k.why })]);
    if (s) n.firstChild.style.background = cfg.colours[s.label];
    return n;
  }));
}
function onTimelineToggle() {
  timeline.open = !timeline.open;
  sessionStorage.setItem("intap-timeline", timeline.open ? "1" : "0");
  renderTimeline();
}

function onNode(node) {
  if (!node.stored) { toast("This skill is still being taught. Wait until the demonstration ends."); return; }
  if (mode === "teach" || (mode === "execute" && runActive())) return;
  if (mode === "execute") mode = "menu";
  selected = selected === node.index ? null : node.index;
  render();
}

// ---- start -------------------------------------------------------------------------------------------------
async function start() {
  const params = new URLSearchParams(location.search);
  if (params.has("token")) {
    sessionStorage.setItem("intap-token", params.get("token"));
    history.replaceState(null, "", location.pathname); // keep the token out of the address bar
  }
  token = sessionStorage.getItem("intap-token");
  cfg = await (await fetch("/config.json", { cache: "no-store" })).json();
  for (const [status, colour] of Object.entries(cfg.status_colours)) {
    document.documentElement.style.setProperty(`--${status}`, colour);
  }
  $("btn-play").addEventListener("pointerdown", onMainPress);
  $("btn-play").addEventListener("pointerup", onMainRelease);
  $("btn-play").addEventListener("pointercancel", () => { pressedAction = null; });
  $("btn-play").onclick = onMainClick;
  // teach mode from the menu at any time, a task there or not (the new demonstration's skills are appended)
  $("btn-teach").onclick = () => { mode = "teach"; recorded = false; selected = null; render(); };
  $("btn-reload").onclick = onReload;
  $("btn-edit").onclick = onEdit;
  $("btn-delete").onclick = onDelete;
  $("btn-exit").onclick = onExit;
  $("ed-relabel").onclick = onRelabel;
  $("ed-params").onclick = onParams;
  $("ed-insert-before").onclick = () => onInsert(false);
  $("ed-insert-after").onclick = () => onInsert(true);
  $("ed-remove").onclick = onRemove;
  $("ed-delete-from").onclick = onDeleteFrom;
  $("ed-undo").onclick = () => send("undo", { ...shownRev(), id: makeId() }, () => toast("Undone."));
  $("ed-redo").onclick = () => send("redo", { ...shownRev(), id: makeId() }, () => toast("Redone."));
  $("ed-done").onclick = () => { mode = "menu"; render(); };
  $("btn-timeline").onclick = onTimelineToggle;
  for (const id of ["tl-position", "tl-rotation"]) {
    $(id).addEventListener("input", showTolerances); // the value beside the slider follows the finger
    $(id).addEventListener("change", renderTimeline); // the time line is asked again when the finger lifts
  }
  render();
  connect();
}

// for a person at the browser's console (and the tests): the state, the mode, and the raw socket
window.intap = {
  get state() { return st; },
  get mode() { return mode; },
  get timeline() { return timeline.data; },
  get mainButton() { return { action: mainButton.action, guarded: performance.now() < mainButton.guardUntil }; },
  sendRaw(text) { ws.send(text); },
};
start();
