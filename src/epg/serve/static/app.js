// epg serve web app: ask, choose "which one?", see the route; search or re-localize with a picture.
// Everything the server or the user sends is shown with textContent / SVG attributes, never as HTML.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const EXAMPLES = ["Where is the cat?", "Take me to the sofa", "a plant", "the kitchen sink"];
const state = { map: null, nodes: [], edges: [], total: 0, stride: 1, known: new Map(), start: null, route: [],
                goal: null, hits: [], groups: [],
                estimate: null, floorPlan: null, token: sessionStorage.getItem("epg-token") || "",
                images: new Map() };
const $ = (id) => document.getElementById(id);

function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = text;
  return e;
}

function svg(tag, attrs, parent) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, String(v));
  if (parent) parent.appendChild(e);
  return e;
}

function status(text, isError) {
  const s = $("status");
  s.textContent = text || "";
  s.classList.toggle("error", Boolean(isError));
}

class ApiError extends Error {
  constructor(status, message) { super(message); this.status = status; }
}

async function api(path, options) {
  const opts = Object.assign({ headers: {} }, options || {});
  if (state.token) opts.headers["Authorization"] = "Bearer " + state.token;
  if (opts.json !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(opts.json);
    delete opts.json;
  }
  const reply = await fetch(path, opts);
  if (reply.status === 401) {
    $("token-bar").hidden = false;
    $("token-input").focus();
  }
  if (!reply.ok) {
    let message = reply.status + " " + reply.statusText;
    try { message = (await reply.json()).error || message; } catch (e) { /* not JSON */ }
    throw new ApiError(reply.status, message);
  }
  return reply;
}

const mapPath = () => "/api/maps/" + encodeURIComponent(state.map);

async function nodeImage(node, size) {
  const key = state.map + "/" + node + "/" + size;
  if (!state.images.has(key)) {
    const p = api(mapPath() + "/nodes/" + node + "/image?size=" + size)
      .then((r) => r.blob()).then((b) => URL.createObjectURL(b));
    p.catch(() => state.images.delete(key));
    state.images.set(key, p);
  }
  return state.images.get(key);
}

function fmt(v, digits) { return Number(v).toFixed(digits === undefined ? 2 : digits); }
function poseText(hit) {
  const [x, y, z] = hit.position;
  return "(" + fmt(x) + ", " + fmt(y) + ", " + fmt(z) + ") yaw " + fmt(hit.yaw_deg, 0) + "\u00b0";
}

function card(hit, title, badge, onChoose, size) {
  const b = el("button", "card");
  b.type = "button";
  const img = el("img", "thumb");
  img.alt = "view of node " + hit.node;
  nodeImage(hit.node, size || 320).then((url) => { img.src = url; }).catch(() => { img.alt = "image not available"; });
  b.appendChild(img);
  const body = el("div", "body");
  const head = el("div", "title");
  head.appendChild(el("span", "", title));
  if (badge) head.appendChild(el("span", "badge", badge));
  body.appendChild(head);
  // a text hit's bar is its relevance (0-1, found from 0.5); an image hit's its cosine
  const relevant = hit.relevance !== undefined && hit.relevance !== null;
  const value = relevant ? hit.relevance : hit.score;
  const label = relevant ? " \u00b7 relevance " : " \u00b7 cosine ";
  body.appendChild(el("div", "meta", "node " + hit.node + label + fmt(value, 2)));
  body.appendChild(el("div", "meta", poseText(hit)));
  const bar = el("div", "bar-score");
  bar.title = relevant ? "relevance to the question (0 to 1; found from 0.5)" : "cosine similarity";
  const fill = el("span");
  fill.style.width = Math.max(0, Math.min(100, value * 100)).toFixed(0) + "%";
  bar.appendChild(fill);
  body.appendChild(bar);
  b.appendChild(body);
  b.addEventListener("click", () => {
    for (const c of b.parentElement.querySelectorAll(".card")) c.classList.remove("chosen");
    b.classList.add("chosen");
    onChoose(hit);
  });
  return b;
}

// ---- the top-down map -------------------------------------------------------------------
function planOf(position) {
  // nearest node's plan coordinates are exact for nodes; other points use the same basis
  const n = state.nodes;
  if (!n.length) return [0, 0];
  let best = n[0], bestD = Infinity;
  for (const node of n) {
    const d = (node.position[0] - position[0]) ** 2 + (node.position[1] - position[1]) ** 2 +
              (node.position[2] - position[2]) ** 2;
    if (d < bestD) { bestD = d; best = node; }
  }
  if (bestD < 1e-9) return best.plan;
  const [ux, uy, uz] = state.up;
  // e1: world axis least aligned with up, projected; e2 = up x e1 (as epg.geometry.poses.horizontal_basis)
  const ab = [Math.abs(ux), Math.abs(uy), Math.abs(uz)];
  const i = ab.indexOf(Math.min(...ab));
  const axis = [0, 0, 0]; axis[i] = 1;
  const dot = axis[0] * ux + axis[1] * uy + axis[2] * uz;
  let e1 = [axis[0] - dot * ux, axis[1] - dot * uy, axis[2] - dot * uz];
  const l = Math.hypot(...e1); e1 = e1.map((v) => v / l);
  const e2 = [uy * e1[2] - uz * e1[1], uz * e1[0] - ux * e1[2], ux * e1[1] - uy * e1[0]];
  return [position[0] * e1[0] + position[1] * e1[1] + position[2] * e1[2],
          position[0] * e2[0] + position[1] * e2[1] + position[2] * e2[2]];
}

function drawPlan() {
  const plan = $("plan");
  while (plan.firstChild) plan.removeChild(plan.firstChild);
  const nodes = state.nodes;
  if (!nodes.length) return;
  const xs = nodes.map((n) => n.plan[0]), ys = nodes.map((n) => -n.plan[1]);
  const fp = state.floorPlan;
  if (fp && fp.available) {
    xs.push(fp.x0, fp.x0 + fp.width * fp.cell);
    ys.push(-fp.y0, -(fp.y0 + fp.height * fp.cell));
  }
  const pad = 0.8;
  const minX = Math.min(...xs) - pad, maxX = Math.max(...xs) + pad;
  const minY = Math.min(...ys) - pad, maxY = Math.max(...ys) + pad;
  const w = maxX - minX, h = maxY - minY;
  plan.setAttribute("viewBox", [minX, minY, w, h].join(" "));
  plan.setAttribute("preserveAspectRatio", "xMidYMid meet");
  const s = Math.max(w, h) / 60;  // marker size scales with the map
  // plan coordinates by node id: the listed nodes (a large map lists an even sample) and every
  // node an answer placed (route waypoints, goals, hits)
  const P = (id) => { const p = state.known.get(id); return p ? [p[0], -p[1]] : null; };
  if (fp && fp.available) {
    // the scene cloud seen from above, under everything else (row 0 is the largest plan y)
    svg("image", { id: "floor-plan", href: fp.image, x: fp.x0, y: -(fp.y0 + fp.height * fp.cell),
                   width: fp.width * fp.cell, height: fp.height * fp.cell,
                   preserveAspectRatio: "none", class: "floor-plan" }, plan);
  }
  const edges = svg("g", {}, plan);
  for (const e of state.edges) {
    const a = P(e.a), b = P(e.b);
    if (!a || !b) continue;
    svg("line", { x1: a[0], y1: a[1], x2: b[0], y2: b[1], class: "edge", "stroke-width": s * 0.25 }, edges);
  }
  if (state.route.length > 1) {
    const pts = state.route.map(P).filter((p) => p).map((p) => p.join(",")).join(" ");
    svg("polyline", { id: "route", points: pts, class: "route", "stroke-width": s * 0.9 }, plan);
  }
  const hitSet = new Set(state.hits.map((h) => h.node));
  const dots = svg("g", {}, plan);
  for (const n of nodes) {
    const [x, y] = [n.plan[0], -n.plan[1]];
    const [dx, dy] = n.plan_direction;
    const norm = Math.hypot(dx, dy) || 1;
    svg("line", { x1: x, y1: y, x2: x + (dx / norm) * s * 1.6, y2: y - (dy / norm) * s * 1.6, class: "tick",
                  "stroke-width": s * 0.22 }, dots);
    const c = svg("circle", { cx: x, cy: y, r: hitSet.has(n.node) ? s * 0.75 : s * 0.45,
                              class: hitSet.has(n.node) ? "hit" : "node" }, dots);
    const t = svg("title", {}, c);
    t.textContent = "node " + n.node + " " + poseText(n);
  }
  if (state.goal !== null && P(state.goal)) {
    const [x, y] = P(state.goal);
    svg("circle", { id: "goal-mark", cx: x, cy: y, r: s * 1.1, class: "goal", "stroke-width": s * 0.25 }, plan);
  }
  if (state.start) {
    const [x, y] = [state.start.plan[0], -state.start.plan[1]];
    svg("circle", { id: "start-mark", cx: x, cy: y, r: s * 1.0, class: "start", "stroke-width": s * 0.25 }, plan);
  }
  state.groups.forEach((g, i) => {
    const at = P(g.representative.node);
    if (!at) return;
    const [nx, ny] = at;
    const [x, y] = [nx + s * 2.2, ny - s * 2.2];  // beside the node, clear of start and goal marks
    svg("circle", { cx: x, cy: y, r: s * 1.5, class: "group-mark", "stroke-width": s * 0.25 }, plan);
    const label = svg("text", { x, y, class: "label", "font-size": s * 2 }, plan);
    label.textContent = String(i + 1);
  });
  const bar = Math.max(0.5, Math.pow(10, Math.floor(Math.log10(w / 5))));
  const bx = minX + pad * 0.4, by = maxY - pad * 0.35;
  svg("line", { x1: bx, y1: by, x2: bx + bar, y2: by, class: "scale", "stroke-width": s * 0.2 }, plan);
  const st = svg("text", { x: bx, y: by - s * 0.8, class: "scale-text", "font-size": s * 1.2 }, plan);
  st.textContent = bar + " m";
}

function setStart(position, yaw, why) {
  state.start = { position, yaw_deg: yaw, plan: planOf(position) };
  state.route = []; state.goal = null;
  $("route-info").textContent = "Start: " + why + ".";
  drawPlan();
}

function planClick(event) {
  const plan = $("plan");
  if (!state.nodes.length) return;
  const pt = plan.createSVGPoint();
  pt.x = event.clientX; pt.y = event.clientY;
  const p = pt.matrixTransform(plan.getScreenCTM().inverse());
  let best = state.nodes[0], bestD = Infinity;
  for (const n of state.nodes) {
    const d = (n.plan[0] - p.x) ** 2 + (-n.plan[1] - p.y) ** 2;
    if (d < bestD) { bestD = d; best = n; }
  }
  setStart(best.position, best.yaw_deg, "node " + best.node + " (clicked)");
}

// ---- answers ----------------------------------------------------------------------------
async function routeTo(hit) {
  if (!state.start) return;
  status("Planning a route to node " + hit.node + " \u2026");
  try {
    const t0 = performance.now();
    const r = await api("/api/navigate", { method: "POST", json: { map: state.map, goal: hit.node,
      from: { x: state.start.position[0], y: state.start.position[1], z: state.start.position[2],
              yaw_deg: state.start.yaw_deg } } });
    const nav = await r.json();
    state.goal = nav.goal.node;
    remember([nav.goal, ...nav.waypoints]);
    const info = $("route-info");
    info.textContent = "";
    if (nav.reachable) {
      state.route = nav.waypoints.filter((w) => w.node !== null).map((w) => w.node);
      info.appendChild(el("span", "", "Route to node " + nav.goal.node + ": "));
      info.appendChild(el("strong", "", fmt(nav.length_m) + " m"));
      info.appendChild(el("span", "", ", " + state.route.length + " waypoints"));
      if (nav.warning) info.appendChild(el("span", "", " (" + nav.warning + ")"));
    } else {
      state.route = [];
      info.textContent = "Node " + nav.goal.node + " is not connected to the start.";
    }
    drawPlan();
    status("Route planned in " + Math.round(performance.now() - t0) + " ms.");
  } catch (e) { status(e.message, true); }
}

function showMatches(title, hits) {
  $("matches").hidden = !hits.length;
  $("matches-title").textContent = title;
  const box = $("results");
  box.textContent = "";
  hits.forEach((h, i) => box.appendChild(card(h, "#" + (i + 1), "", routeTo, 200)));
}

async function ask(question) {
  question = question.trim();
  if (!question || !state.map) return;
  const button = $("ask-button");
  button.disabled = true;
  status("Looking \u2026");
  try {
    const t0 = performance.now();
    const answer = await (await api("/api/ask", { method: "POST", json: { map: state.map, question, k: 10 } })).json();
    const ms = Math.round(performance.now() - t0);
    state.groups = answer.groups;
    remember(answer.groups.map((g) => g.representative));
    state.hits = answer.groups.flatMap((g) => g.members.map((node) => ({ node })));
    state.route = []; state.goal = null;
    const panel = $("answer"), groups = $("groups");
    panel.hidden = false;
    groups.textContent = "";
    panel.classList.toggle("alert", !answer.found);
    if (!answer.found || !answer.groups.length) {
      $("answer-title").textContent = "Not found: \u201c" + answer.query + "\u201d is not in this map";
      $("answer-note").textContent = answer.found === false
        ? "Best relevance " + fmt(answer.best_relevance) + ", below the encoder\u2019s threshold " +
          fmt(answer.threshold) + ". No route is planned; the closest views below are not a match."
        : "The map is empty.";
    } else if (answer.ambiguous) {
      $("answer-title").textContent = "Which one? \u201c" + answer.query + "\u201d is in " +
        answer.groups.length + " places";
      $("answer-note").textContent = "These views do not see the same thing. Pick one to get a route there.";
    } else {
      $("answer-title").textContent = "Found \u201c" + answer.query + "\u201d";
      $("answer-note").textContent = "One place; the route is on the map.";
    }
    answer.groups.forEach((g, i) => {
      const c = card(g.representative, "Place " + (i + 1), g.members.length + (g.members.length === 1 ? " view" : " views"),
                     routeTo, 320);
      c.classList.add("group-card");
      groups.appendChild(c);
    });
    drawPlan();
    status("Answered in " + ms + " ms (" + answer.overlap + " overlap).");
    const q = await (await api("/api/query", { method: "POST", json: { map: state.map, text: answer.query, k: 8 } })).json();
    showMatches((q.found === false ? "Closest views (not a match) for \u201c" : "Best matching views for \u201c") +
                q.query + "\u201d", q.results);
    if (answer.groups.length === 1) await routeTo(answer.groups[0].representative);
    else if (answer.ambiguous) groups.querySelector(".card").focus();
  } catch (e) {
    status(e.message, true);
  } finally {
    button.disabled = false;
  }
}

async function withImage(file) {
  if (!file || !state.map) return;
  $("drop-text").textContent = file.name;
  status("Searching with " + file.name + " \u2026");
  try {
    const t0 = performance.now();
    const form = () => { const f = new FormData(); f.append("map", state.map); f.append("image", file); return f; };
    const q = await (await api("/api/query", { method: "POST", body: form() })).json();
    state.hits = q.results; state.groups = [];
    showMatches("Views that look like " + file.name, q.results);
    const loc = await (await api("/api/locate", { method: "POST", body: form() })).json();
    const box = $("locate");
    box.hidden = false;
    box.textContent = "";
    const img = el("img");
    img.alt = "your image";
    img.src = URL.createObjectURL(file);
    box.appendChild(img);
    box.appendChild(locationCard(loc, file.name));
    status("Searched and re-localized in " + Math.round(performance.now() - t0) + " ms.");
  } catch (e) { status(e.message, true); }
}

const VERDICT_TITLE = { known: "You are here: ", unknown: "Unknown place: ",
                        undetermined: "Cannot tell whether the map knows this place: " };

// A re-localization answer with its verdict: only a known place moves the start point; for an
// unknown or undetermined one the user may choose "use anyway".
function locationCard(loc, name) {
  const verdict = loc.verdict || (loc.known === true ? "known" : loc.known === false ? "unknown" : "undetermined");
  const text = el("div", "verdict verdict-" + verdict);
  text.appendChild(el("strong", "", VERDICT_TITLE[verdict] || "Verdict: "));
  text.appendChild(el("span", "", (verdict === "known" ? "" : "the closest node is ") + poseText(loc) +
                      " \u00b7 " + loc.method + " \u00b7 confidence " + fmt(loc.confidence, 3)));
  text.appendChild(el("div", "verdict-line", "Verdict: " + verdict +
                      (loc.verdict_reason ? " \u2014 " + loc.verdict_reason : "")));
  if (verdict === "known") {
    setStart(loc.position, loc.yaw_deg, "re-localized from " + name);
  } else {
    const use = el("button", "use-anyway", "Use anyway");
    use.type = "button";
    use.addEventListener("click", () => {
      setStart(loc.position, loc.yaw_deg, "re-localized from " + name + " (" + verdict + " place, used anyway)");
      use.disabled = true;
    });
    text.appendChild(use);
  }
  return text;
}

function showNodes(answer) {
  // a map of more nodes than one answer lists comes as every stride-th node, without edges
  state.nodes = answer.nodes; state.edges = answer.edges; state.up = answer.up;
  state.total = answer.total; state.stride = answer.stride;
  state.known = new Map(answer.nodes.map((n) => [n.node, n.plan]));
  $("map-sample").textContent = answer.sampled
    ? "Drawn: every " + answer.stride + "th of " + answer.total + " nodes, without edges." : "";
}

function remember(hits) {
  // where an answer's nodes lie on the plan, for the ones the node list left out
  for (const h of hits) {
    if (h && h.node !== null && h.node !== undefined && h.position && !state.known.has(h.node)) {
      state.known.set(h.node, planOf(h.position));
    }
  }
}

function mapFacts(info) {
  const enc = Object.entries(info.encoders).map(([m, e]) => m + ": " + e.name).join(", ");
  const live = info.live ? " \u00b7 live: queue " + info.live.queue_depth + ", lag " + fmt(info.live.lag_s) + " s"
    : "";
  $("map-facts").textContent = info.nodes + " nodes \u00b7 " + enc + live;
}

const LIVE_POLL_MS = 1500;

async function pollLive(name) {
  // a live map grows while the robot drives: redraw the plan when its node count changes
  if (state.map !== name) return;
  try {
    const info = await (await api(mapPath())).json();
    mapFacts(info);
    if (info.nodes !== state.total) {
      showNodes(await (await api(mapPath() + "/nodes")).json());
      state.images.clear();
      drawPlan();
    }
  } catch (e) {
    status(e.message, true);
  }
  setTimeout(() => pollLive(name), LIVE_POLL_MS);
}

async function loadMap(name) {
  state.map = name;
  state.images.clear();
  state.hits = []; state.groups = []; state.route = []; state.goal = null;
  const info = await (await api(mapPath())).json();
  mapFacts(info);
  if (info.live) setTimeout(() => pollLive(name), LIVE_POLL_MS);
  showNodes(await (await api(mapPath() + "/nodes")).json());
  state.floorPlan = await (await api(mapPath() + "/floorplan")).json();
  $("legend-plan").hidden = !state.floorPlan.available;
  if (state.nodes.length) {
    const first = state.nodes[0];
    setStart(first.position, first.yaw_deg, "node 0, where the recording began (click the map to move it)");
  } else {
    drawPlan();
  }
}

async function loadMaps() {
  try {
    const maps = await (await api("/api/maps")).json();
    const select = $("map-select");
    select.textContent = "";
    for (const m of maps) {
      const o = el("option", "", m.name + " (" + m.nodes + " nodes)");
      o.value = m.name;
      select.appendChild(o);
    }
    if (!maps.length) {
      status("No map yet: create a live map (POST /api/maps, or epg live).");
      setTimeout(loadMaps, LIVE_POLL_MS);
      return;
    }
    await loadMap(maps[0].name);
    status("Ready. Ask a question and press Enter.");
  } catch (e) {
    status(e.status === 401 ? "Enter the server's token above." : e.message, true);
  }
}

function setup() {
  const hash = new URLSearchParams(location.hash.slice(1));
  if (hash.get("token")) {
    state.token = hash.get("token");
    sessionStorage.setItem("epg-token", state.token);
    history.replaceState(null, "", location.pathname);
  }
  for (const ex of EXAMPLES) {
    const b = el("button", "", ex);
    b.type = "button";
    b.addEventListener("click", () => { $("question").value = ex; ask(ex); });
    $("examples").appendChild(b);
  }
  $("ask-form").addEventListener("submit", (e) => { e.preventDefault(); ask($("question").value); });
  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    state.token = $("token-input").value.trim();
    sessionStorage.setItem("epg-token", state.token);
    $("token-bar").hidden = true;
    loadMaps();
  });
  $("plan").addEventListener("click", planClick);
  const drop = $("drop"), file = $("file");
  drop.addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === " ") { e.preventDefault(); file.click(); }
  });
  file.addEventListener("change", () => withImage(file.files[0]));
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    withImage(e.dataTransfer.files[0]);
  });
  $("map-select").addEventListener("change", (e) => loadMap(e.target.value).catch((err) => status(err.message, true)));
  loadMaps();
}

document.addEventListener("DOMContentLoaded", setup);
