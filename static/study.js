// The participant's flow on the study page (docs/game.md): join, consent, instructions,
// the game (game.js), the survey, and the end (a form POSTed to MTurk, or a Prolific
// completion code). The page's template hands over the launch parameters, the study and
// the server's limits (`limits`: never copied here) in a JSON script tag; the session
// token lives in sessionStorage, keyed by assignment, so a reload resumes where the
// participant was.

import { Game } from "./game.js";
import { duration, plural } from "./game/words.js";

const page = JSON.parse(document.getElementById("page-data").textContent);
const launch = page.launch;
const study = page.study;
const limits = page.limits;
const storeKey = `assistlab:${study.id}:${launch.assignment_id}`;
// how a worker withdraws, in the words of the platform they came from
const RETURN_IT = {
  mturk: "Please return the HIT",
  prolific: "Please return the study on Prolific",
}[launch.platform] ?? "Please close this page";
// The survey's answers take no key until this long after it shows, and then only once
// the worker clicks or tabs into them: the game's arrows and Space, still pressed when
// the last trial ends, must not answer a question (docs/game.md).
const SURVEY_PAUSE_MS = 1000;

let token = null;
let game = null;

class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

async function api(path, { method = "GET", body } = {}) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (token) headers.Authorization = `Bearer ${token}`;
  let response;
  try {
    response = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch {
    throw new ApiError(0, "The server cannot be reached. Check your connection and try again.");
  }
  let data = null;
  try {
    data = await response.json();
  } catch {
    data = null;
  }
  if (!response.ok) {
    const detail = data && data.detail;
    const text = typeof detail === "string" ? detail : JSON.stringify(detail ?? response.status);
    throw new ApiError(response.status, text);
  }
  return data;
}

// --- screens ---------------------------------------------------------------------------

function show(id) {
  for (const section of document.querySelectorAll("[data-screen]")) {
    section.hidden = section.id !== `screen-${id}`;
  }
  document.body.dataset.view = id;
  const target = document.querySelector(`#screen-${id} [data-autofocus]:not([disabled])`);
  if (target) target.focus();
}

function message(title, text) {
  document.getElementById("message-title").textContent = title;
  document.getElementById("message-text").textContent = text;
  show("message");
}

function $(id) {
  return document.getElementById(id);
}

// --- the flow --------------------------------------------------------------------------

async function main() {
  if (launch.preview) {
    // a preview shows the task, but nothing may start: no join, no token
    $("preview-notice").hidden = false;
    $("start-button").disabled = true;
    show("instructions");
    return;
  }
  let status = null;
  let resumed = false;
  token = sessionStorage.getItem(storeKey);
  if (token) {
    try {
      status = (await api("/api/me")).status;
      resumed = true;
    } catch (err) {
      if (err.status !== 401) return message("Something went wrong", err.message);
      token = null;
    }
  }
  if (!token) {
    try {
      const joined = await join();
      token = joined.token;
      status = joined.status;
      resumed = joined.resumed;
      sessionStorage.setItem(storeKey, token);
    } catch (err) {
      if (err.status === 409 && err.message.includes("recovery code")) return askRecovery(err);
      if (err.status === 403) {
        // the server's reason names studies by their internal ids: not for the worker
        console.info("assistlab: join refused:", err.message);
        return message(
          "You cannot take part in this study",
          "Our records show that you have already taken part in this study, or in one " +
            "like it. It is for people who have not taken part before. " +
            `${RETURN_IT}; thank you for your interest.`,
        );
      }
      if (err.status === 409) return message("This is a preview", err.message);
      return message("The task could not start", err.message);
    }
  }
  route(status, resumed);
}

// --- proof of a join again (docs/participants.md, "Joining again") ----------------------
// The first join of an attempt answers with a resume key; the page keeps it in
// localStorage (it outlives the tab, unlike the session token) under the worker id, and
// every later join sends the keys it holds for that worker: the server resumes the
// attempt, or recognises a repeat, only for a browser that can prove it.

function workerKey() {
  const id = (launch.worker_id ?? "").trim();
  const normal = { mturk: id.toUpperCase(), prolific: id.toLowerCase() }[launch.platform] ?? id;
  return `assistlab:resume:${launch.platform}:${normal}`;
}

function resumeKeys() {
  try {
    const keys = JSON.parse(localStorage.getItem(workerKey()) ?? "[]");
    return Array.isArray(keys) ? keys.filter((k) => typeof k === "string").slice(-limits.max_resume_keys) : [];
  } catch {
    return []; // storage off or unreadable: the join goes without proof
  }
}

function keepResumeKey(key) {
  if (!key) return;
  try {
    const keys = resumeKeys().filter((k) => k !== key);
    keys.push(key);
    localStorage.setItem(workerKey(), JSON.stringify(keys.slice(-limits.max_resume_keys)));
  } catch {
    // storage off: a reload still resumes from sessionStorage's token
  }
}

/** 32 random bytes, URL-safe base64: a resume key. */
function randomKey() {
  const bytes = crypto.getRandomValues(new Uint8Array(32));
  return btoa(String.fromCharCode(...bytes))
    .replace(/\+/g, "-")
    .replace(/\//g, "_")
    .replace(/=+$/, "");
}

/** The key this page proposes for a new place under this assignment: kept before the
 * join is sent, so a join repeated after a lost answer (a reload) proves itself. */
function proposedKey() {
  const name = `${workerKey()}:${(launch.assignment_id ?? "").trim()}:proposed`;
  try {
    let key = localStorage.getItem(name);
    if (!key) {
      key = randomKey();
      localStorage.setItem(name, key);
    }
    return key;
  } catch {
    return randomKey(); // storage off: good for this page only
  }
}

async function join(extraKey) {
  const keys = resumeKeys();
  if (extraKey) keys.push(extraKey);
  const joined = await api("/api/join", {
    method: "POST",
    body: {
      platform: launch.platform,
      worker_id: launch.worker_id,
      assignment_id: launch.assignment_id,
      hit_id: launch.hit_id,
      external_session_id: launch.external_session_id,
      resume_keys: keys.slice(-(limits.max_resume_keys - 1)),
      new_key: proposedKey(),
    },
  });
  keepResumeKey(joined.resume_key);
  if (extraKey) keepResumeKey(extraKey);
  return joined;
}

/** The attempt was started in a browser that kept its key: ask for a recovery code. */
function askRecovery(err) {
  const form = $("recovery-form");
  const input = $("recovery-code");
  const error = $("recovery-error");
  console.info("assistlab: join needs proof:", err.message);
  input.dataset.autofocus = "";
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const code = input.value.trim();
    if (!code) {
      error.textContent = "Please enter the code the researcher sent you.";
      return;
    }
    error.textContent = "";
    try {
      const joined = await join(code);
      token = joined.token;
      sessionStorage.setItem(storeKey, token);
      route(joined.status, joined.resumed);
    } catch (again) {
      error.textContent =
        again.status === 409 ? "That code does not fit this task: check it and try again." :
        again.message;
    }
  });
  show("recovery");
}

function route(status, resumed) {
  switch (status) {
    case "allocated":
      return showConsent();
    case "consented":
      return showInstructions();
    case "started":
      return startGame(resumed);
    case "completed":
      return showSurvey();
    case "submitted":
      return finish(true);
    case "abandoned":
      return message(
        "Your part in this study has ended",
        "The study ended your session (for example, the page was reloaded during a trial, " +
          `which this study does not allow). ${RETURN_IT}: it cannot be submitted.`,
      );
    case "screened_out":
      return screenedOut();
    default:
      return message(
        "This session has ended",
        `Your session is ${status}: there is nothing more to do here.`,
      );
  }
}

function showConsent() {
  const check = $("consent-check");
  const button = $("consent-button");
  check.dataset.autofocus = "";
  check.addEventListener("change", () => {
    button.disabled = !check.checked;
  });
  button.addEventListener("click", async () => {
    button.disabled = true;
    try {
      await api("/api/consent", { method: "POST" });
      showInstructions();
    } catch (err) {
      $("consent-error").textContent = err.message;
      button.disabled = false;
    }
  });
  show("consent");
}

async function showInstructions() {
  let me;
  try {
    me = await api("/api/me");
  } catch (err) {
    return message("Something went wrong", err.message);
  }
  // nothing about an assistant for a participant whose robot is never switched
  $("assist-note").hidden = !me.assisted;
  $("assist-control").hidden = !me.assisted;
  const button = $("start-button");
  button.dataset.autofocus = "";
  const check = me.comprehension;
  button.onclick = () => {
    button.onclick = null; // one start, however many clicks
    return check && !check.passed ? showCheck(check) : startGame(false);
  };
  show("instructions");
}

/** The controls check ([attention] comprehension_tries): graded by the server. */
function showCheck(check) {
  const form = $("check-form");
  form.replaceChildren();
  check.questions.forEach((q) => {
    const set = document.createElement("fieldset");
    set.dataset.question = q.id;
    const legend = document.createElement("legend");
    const note = document.createElement("span");
    note.className = "wrong-note";
    note.hidden = true;
    note.textContent = " (not right: try again)";
    legend.append(q.prompt, note);
    set.append(legend);
    q.choices.forEach((text, i) => {
      const label = document.createElement("label");
      const input = document.createElement("input");
      input.type = "radio";
      input.name = q.id;
      input.value = String(i);
      label.append(input, ` ${text}`);
      set.append(label);
    });
    form.append(set);
  });
  const again = document.createElement("button");
  again.type = "button";
  again.textContent = "Read the instructions again";
  again.addEventListener("click", () => showInstructions());
  const submit = document.createElement("button");
  submit.type = "submit";
  submit.id = "check-submit";
  submit.textContent = "Check my answers";
  const row = document.createElement("p");
  row.append(submit, " ", again);
  form.append(row);
  const error = $("check-error");
  error.textContent = `You have ${plural(check.tries_left, "try", "tries")}.`;
  form.onsubmit = async (ev) => {
    ev.preventDefault();
    const answers = {};
    for (const q of check.questions) {
      const chosen = form.querySelector(`input[name="${q.id}"]:checked`);
      if (chosen) answers[q.id] = Number(chosen.value);
    }
    submit.disabled = true;
    let result;
    try {
      result = await api("/api/comprehension", { method: "POST", body: { answers } });
    } catch (err) {
      error.textContent = err.message;
      submit.disabled = false;
      return;
    }
    if (result.passed) return startGame(false);
    if (result.status === "screened_out") return screenedOut();
    for (const set of form.querySelectorAll("fieldset")) {
      const wrong = result.wrong.includes(set.dataset.question);
      set.classList.toggle("wrong", wrong);
      set.querySelector(".wrong-note").hidden = !wrong; // said in words, not by colour alone
    }
    const n = result.wrong.length;
    error.textContent =
      `Not quite: ${plural(n, "answer is", "answers are")} not right (marked). ` +
      `Read the controls again if you like; you have ${plural(result.tries_left, "try", "tries")} left.`;
    submit.disabled = false;
  };
  show("check");
}

function screenedOut() {
  return message(
    "Thank you for your interest",
    "The answers to the controls check were not right, so this task ends here: the " +
      `game needs the controls to be clear. ${RETURN_IT}; it cannot be submitted. ` +
      "Thank you for your time.",
  );
}

function startGame(resumed) {
  show("game");
  game = new Game({
    root: $("game"),
    canvas: $("game-canvas"),
    token,
    practiceTrials: study.practice_trials,
    minKeyIntervalMs: limits.min_key_interval_ms,
    onCounter: (text) => {
      $("trial-counter").textContent = text;
    },
    onMode: (text) => {
      $("mode-label").textContent = text;
    },
    onCue: (text) => {
      $("cue").textContent = text || "\u00a0";
    },
    onStatus: (text) => {
      $("status-line").textContent = text || "\u00a0";
    },
    onDescribe: (text) => {
      $("game-text").textContent = text;
    },
    payment: study.payment,
    idle: {
      promptSeconds: study.attention.idle_prompt_seconds,
      timeoutMinutes: study.attention.idle_timeout_minutes,
    },
    onBreak: showBreak,
    onIdle: (shown) => {
      $("idle-prompt").hidden = !shown;
    },
    onIdleTimeout: idleTimeout,
    onFinished: () => {
      game = null;
      showSurvey();
    },
    onFatal: (text) => message("The game stopped", text),
  });
  if (resumed) game.logEvent("reload", { resumed: true });
  game.start();
}

/** A trial's end screen over the grid (null: hide it). */
function showBreak(info) {
  const box = $("trial-end");
  if (!info) {
    box.hidden = true;
    return;
  }
  $("trial-end-title").textContent = info.title;
  $("trial-end-lines").replaceChildren(
    ...info.lines.map((text) => {
      const p = document.createElement("p");
      p.textContent = text;
      return p;
    }),
  );
  const button = $("trial-end-button");
  button.textContent = info.button;
  button.disabled = !info.ready;
  button.onclick = () => game && game.proceed();
  $("trial-end-hint").textContent = info.hint;
  box.hidden = false;
}

/** No key for the study's idle timeout: the part ends (the server stores abandoned). */
async function idleTimeout() {
  const minutes = study.attention.idle_timeout_minutes;
  const idle = game ? game.idleSeconds() : minutes * 60;
  if (game) game.stop();
  game = null;
  try {
    await api("/api/abandon", { method: "POST", body: { reason: "idle", idle_s: idle } });
  } catch (err) {
    console.warn("assistlab: abandon:", err.message);
  }
  message(
    "Your part in this study has ended",
    `The game saw no key for ${duration(minutes * 60)}, so the study ended your session. ` +
      `${RETURN_IT}: it cannot be submitted.`,
  );
}


function likertItem(item) {
  const set = document.createElement("fieldset");
  set.className = "likert";
  const legend = document.createElement("legend");
  legend.textContent = item.prompt;
  set.append(legend);
  const scale = document.createElement("div");
  scale.className = "likert-scale";
  const low = document.createElement("span");
  low.className = "anchor";
  low.textContent = "Strongly disagree";
  scale.append(low);
  for (let v = 1; v <= (item.scale || 7); v++) {
    const label = document.createElement("label");
    const input = document.createElement("input");
    input.type = "radio";
    input.name = item.id;
    input.value = String(v);
    input.required = true;
    label.append(input, document.createTextNode(String(v)));
    scale.append(label);
  }
  const high = document.createElement("span");
  high.className = "anchor";
  high.textContent = "Strongly agree";
  scale.append(high);
  set.append(scale);
  return set;
}

function textItem(item) {
  const wrap = document.createElement("p");
  const label = document.createElement("label");
  label.htmlFor = `survey-${item.id}`;
  label.textContent = item.prompt;
  const area = document.createElement("textarea");
  area.id = `survey-${item.id}`;
  area.name = item.id;
  area.rows = 4;
  area.maxLength = limits.max_answer_chars;
  wrap.append(label, document.createElement("br"), area);
  return wrap;
}

async function showSurvey() {
  // the items this participant is asked (some only under conditions that assist)
  let items;
  try {
    items = (await api("/api/me")).survey;
  } catch (err) {
    return message("The survey could not be loaded", err.message);
  }
  const form = $("survey-form");
  form.replaceChildren();
  for (const item of items) {
    form.append(item.kind === "likert" ? likertItem(item) : textItem(item));
  }
  const error = document.createElement("p");
  error.className = "form-error";
  error.id = "survey-error";
  error.setAttribute("role", "alert");
  const button = document.createElement("button");
  button.type = "submit";
  button.id = "survey-submit";
  button.textContent = "Submit";
  form.append(error, button);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const answers = {};
    const unanswered = [];
    for (const item of items) {
      if (item.kind === "likert") {
        const chosen = form.querySelector(`input[name="${item.id}"]:checked`);
        if (chosen) answers[item.id] = Number(chosen.value);
        else unanswered.push(item.prompt);
      } else {
        const text = form.elements.namedItem(item.id).value.trim();
        if (text) answers[item.id] = text;
      }
    }
    if (unanswered.length) {
      error.textContent = `Please answer: ${unanswered.join(" / ")}`;
      return;
    }
    button.disabled = true;
    error.textContent = "";
    try {
      await api("/api/survey", { method: "POST", body: { answers } });
      await finish(false);
    } catch (err) {
      error.textContent = err.message;
      button.disabled = false;
    }
  });
  // focus goes to the heading, not to the first answer (arrow keys would choose one),
  // and the answers are inert for a moment: a click or Tab after it reaches them
  form.inert = true;
  form.dataset.paused = "1";
  show("survey");
  setTimeout(() => {
    form.inert = false;
    delete form.dataset.paused;
  }, SURVEY_PAUSE_MS);
}

async function finish(again) {
  let done;
  try {
    done = await api("/api/submit", {
      method: "POST",
      body: { turk_submit_to: launch.turk_submit_to },
    });
  } catch (err) {
    return message("Your work could not be submitted", err.message);
  }
  if (done.mturk_action) {
    const post = () => postToMturk(done.mturk_action, done.assignment_id);
    if (again) {
      $("done-text").textContent =
        "Your work is saved. If Mechanical Turk did not register it, send it again:";
      const button = $("done-button");
      button.hidden = false;
      button.dataset.autofocus = "";
      button.addEventListener("click", post, { once: true });
      return show("done");
    }
    $("done-text").textContent = "Sending your work to Mechanical Turk\u2026";
    show("done");
    return post();
  }
  sessionStorage.removeItem(storeKey);
  $("done-text").textContent = "Your answers are saved. Thank you for taking part.";
  if (done.completion_code) {
    $("done-code").textContent = done.completion_code;
    $("done-code-line").hidden = false;
  }
  if (done.redirect) {
    const line = $("done-redirect");
    const link = document.createElement("a");
    link.href = done.redirect;
    link.textContent = "return to Prolific";
    line.append("You will be taken back to Prolific in a few seconds, or ", link, ".");
    line.hidden = false;
    setTimeout(() => location.assign(done.redirect), 4000);
  }
  show("done");
}

/** MTurk's external question ends with a form POSTed to externalSubmit. */
function postToMturk(action, assignmentId) {
  const form = document.createElement("form");
  form.method = "POST";
  form.action = action;
  const add = (name, value) => {
    const input = document.createElement("input");
    input.type = "hidden";
    input.name = name;
    input.value = String(value);
    form.append(input);
  };
  // the assignment and a flag only: the answers stay on the study's server (MTurk would
  // put every field, free text included, in the requester's results file)
  add("assignmentId", assignmentId);
  add("completed", "1"); // MTurk wants at least one field besides the assignment
  document.body.append(form);
  sessionStorage.removeItem(storeKey);
  form.submit();
}

// --- page events, logged on the game's socket -------------------------------------------

window.addEventListener("focus", () => game && game.logEvent("focus"));
window.addEventListener("blur", () => game && game.logEvent("blur"));
document.addEventListener("visibilitychange", () => {
  if (game) game.logEvent("visibility", { state: document.visibilityState });
});
let resizeTimer = null;
window.addEventListener("resize", () => {
  clearTimeout(resizeTimer);
  resizeTimer = setTimeout(() => {
    if (!game) return;
    game.logEvent("resize", { width: window.innerWidth, height: window.innerHeight });
    game.resize();
  }, 250);
});

main();
