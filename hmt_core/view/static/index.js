"use strict";
// The lap list: direction, frames, duration, zones, writer state (a crashed lap offers its repair).
let COLORS = {}, NAMES = {};  // the registered driving tasks' colours and names (from the server)

function stateCell(lap) {
  if (lap.error) return el("td", {class: "state-error"}, "unreadable: " + lap.error);
  const td = el("td", {class: "state-" + lap.writer_state}, lap.writer_state);
  if (lap.writer_state === "crashed") {
    const msg = el("div", {class: "repair-msg"});
    td.append(" ", el("button", {class: "repair", onclick: async () => {
      try {
        const r = await getJSON("/api/laps/" + encodeURIComponent(lap.name) + "/repair", {method: "POST"});
        msg.textContent = "repaired: " + r.frames + " frames (the original is kept as " + lap.name + ".crashed)";
        setTimeout(load, 300);
      } catch (e) { msg.textContent = e.message; }
    }}, "repair"), el("div", {class: "hint"}, "the writer died; its committed frames are intact. Or: " + lap.repair), msg);
  }
  return td;
}

async function load() {
  const tbody = document.querySelector("#laps tbody");
  try {
    const d = await getJSON("/api/laps");
    for (const t of d.tasks) { COLORS[t.id] = t.color; NAMES[t.id] = t.name; }
    document.getElementById("where").textContent = d.data + (d.checkpoints ? "   checkpoints: " + d.checkpoints : "");
    document.getElementById("message").textContent = d.message || "";
    document.getElementById("spec-error").textContent = d.spec_error || "";
    tbody.replaceChildren(...d.laps.map(lap => el("tr", {"data-lap": lap.name, "data-state": lap.error ? "error" : lap.writer_state},
      el("td", {}, lap.error ? lap.name : el("a", {href: "/lap/" + encodeURIComponent(lap.name)}, lap.name)),
      el("td", {}, lap.direction || ""),
      el("td", {class: "num"}, lap.frames),
      el("td", {class: "num"}, lap.duration_s.toFixed(1) + " s"),
      el("td", {}, ...(lap.zones || []).map(z => el("span", {class: "chip", title: NAMES[z] || "unlabelled", style: "background:" + (COLORS[z] || "#777")}, z))),
      stateCell(lap))));
    document.body.dataset.loaded = "1";
  } catch (e) {
    document.getElementById("message").textContent = e.message;
    document.body.dataset.loaded = "1";
  }
}
load();
