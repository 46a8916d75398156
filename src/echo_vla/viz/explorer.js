// echo-vla memory explorer: a zoomable icicle of the cone tree, node details, instruction search.
// Self-contained: the data sits in the page (script#echo-data); nothing is fetched.
(function () {
  "use strict";
  var SVG_NS = "http://www.w3.org/2000/svg";
  var BAND = 46;          // px per depth band
  var MAX_BANDS = 7;      // bands drawn below the focused node
  var MAX_ROWS = 200;     // entry rows listed for a node
  var data = JSON.parse(document.getElementById("echo-data").textContent);
  var nodes = data.nodes, E = data.entries, S = data.strings;
  var byId = {};
  nodes.forEach(function (n, i) { n.index = i; byId[n.id] = n; });
  var palette = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c",
                 "#ccb974", "#64b5cd"];
  var state = { focus: nodes[0], selected: null, matches: {} };

  function el(tag, attrs, text) {
    var e = document.createElement(tag);
    if (attrs) Object.keys(attrs).forEach(function (k) { e.setAttribute(k, attrs[k]); });
    if (text !== undefined && text !== null) e.textContent = String(text);
    return e;
  }
  function cell(attrs, text) { // a table cell whose text may break after _ : - / . (<wbr>, not in textContent)
    var td = el("td", attrs);
    String(text).split(/([_:\-\/.])/).forEach(function (part, i) {
      if (!part) return;
      td.appendChild(document.createTextNode(part));
      if (i % 2) td.appendChild(document.createElement("wbr"));
    });
    return td;
  }
  function svgEl(tag, attrs) {
    var e = document.createElementNS(SVG_NS, tag);
    Object.keys(attrs).forEach(function (k) { e.setAttribute(k, attrs[k]); });
    return e;
  }
  function branchOf(n) { // the depth-1 ancestor decides the colour
    while (n.p >= 0 && nodes[n.p].p >= 0) n = nodes[n.p];
    return n;
  }
  function colour(n) {
    if (n.p < 0) return "#9a9aa3";
    var b = branchOf(n), base = palette[b.rank % palette.length];
    var t = Math.min(0.6, 0.12 * (n.d - 1));
    var r = parseInt(base.substr(1, 2), 16), g = parseInt(base.substr(3, 2), 16), bl = parseInt(base.substr(5, 2), 16);
    function mix(v) { return Math.round(v + (255 - v) * t); }
    return "rgb(" + mix(r) + "," + mix(g) + "," + mix(bl) + ")";
  }
  nodes[0].ch.forEach(function (ci, k) { nodes[ci].rank = k; });

  function labelOf(n) { return n.label || (n.top.length ? n.top[0][0] : ""); }

  function render() {
    var svg = document.getElementById("chart");
    var width = svg.clientWidth || 900;
    var f = state.focus;
    var deepest = Math.min(data.max_depth, f.d + MAX_BANDS - 1);
    var bands = deepest - f.d + 1;
    svg.setAttribute("height", String(bands * BAND));
    svg.setAttribute("viewBox", "0 0 " + width + " " + bands * BAND);
    while (svg.firstChild) svg.removeChild(svg.firstChild);
    var scale = f.size > 0 ? width / f.size : 0;
    var lo = f.x, hi = f.x + f.size;
    var last = null;  // the selected cell is drawn last so that no neighbour's stroke covers its outline
    nodes.forEach(function (n) {
      if (n.d < f.d || n.d > deepest || n.size <= 0) return;
      if (n.x < lo - 1e-9 || n.x + n.size > hi + 1e-9) return;
      if (n.d === f.d && n !== f) return;
      var w = n.size * scale;
      if (w < 0.5) return;
      var g = svgEl("g", { "class": "cell", "data-node-id": n.id, "data-depth": String(n.d) });
      if (state.selected === n) g.classList.add("selected");
      if (state.matches[n.id]) g.classList.add("match");
      var x = (n.x - lo) * scale, y = (n.d - f.d) * BAND;
      var rect = svgEl("rect", { x: x.toFixed(2), y: String(y), width: Math.max(w, 0.5).toFixed(2),
                                 height: String(BAND - 2), fill: colour(n) });
      var title = document.createElementNS(SVG_NS, "title");
      title.textContent = labelOf(n) + " (" + n.size + " memories, node " + n.id + ")";
      rect.appendChild(title);
      g.appendChild(rect);
      if (w > 46) {
        var text = svgEl("text", { x: (x + 4).toFixed(2), y: String(y + BAND / 2 + 4) });
        var lab = labelOf(n), maxc = Math.floor((w - 8) / 6.2);
        text.textContent = lab.length > maxc ? lab.slice(0, Math.max(1, maxc - 1)) + "\u2026" : lab;
        g.appendChild(text);
      }
      g.addEventListener("click", function (ev) { ev.stopPropagation(); onNodeClick(n); });
      if (state.selected === n) last = g; else svg.appendChild(g);
    });
    if (last) svg.appendChild(last);
    renderBreadcrumb();
  }

  function renderBreadcrumb() {
    var bc = document.getElementById("breadcrumb");
    while (bc.firstChild) bc.removeChild(bc.firstChild);
    var path = [], n = state.focus;
    while (n) { path.unshift(n); n = n.p >= 0 ? nodes[n.p] : null; }
    path.forEach(function (p, i) {
      if (i) bc.appendChild(document.createTextNode(" \u203a "));
      var a = el("a", { "data-node-id": p.id }, (p.p < 0 ? "root" : labelOf(p) || "node " + p.id));
      a.addEventListener("click", function () { zoom(p); });
      bc.appendChild(a);
    });
  }

  function zoom(n) { state.focus = n; render(); }

  function onNodeClick(n) {
    if (n === state.focus && n.p >= 0) { // clicking the top band zooms out one level
      zoom(nodes[n.p]);
      select(n);
      return;
    }
    select(n);
    if (n.ch.length) zoom(n); else render();
  }

  function subtreeRows(n, limit) {
    var out = [], stack = [n];
    while (stack.length && out.length < limit) {
      var m = stack.pop();
      for (var i = 0; i < m.e.length && out.length < limit; i++) out.push(m.e[i]);
      for (var j = m.ch.length - 1; j >= 0; j--) stack.push(nodes[m.ch[j]]);
    }
    return out;
  }

  function select(n) {
    state.selected = n;
    var panel = document.getElementById("panel");
    while (panel.firstChild) panel.removeChild(panel.firstChild);
    panel.appendChild(el("h2", { id: "node-title" }, labelOf(n) || "(unlabelled node)"));
    var dl = el("dl");
    function row(k, v) { dl.appendChild(el("dt", null, k)); dl.appendChild(el("dd", null, v)); }
    row("node", n.id);
    row("depth", n.d);
    row("memories in subtree", n.size);
    row("merged count", n.w);
    row("children", n.ch.length);
    if (data.visits) row("retrieval visits", data.visits[n.id] || 0);
    panel.appendChild(dl);
    if (n.top.length) {
      panel.appendChild(el("h3", null, "Most frequent sub-goals"));
      var ul = el("ul");
      n.top.forEach(function (t) { ul.appendChild(el("li", null, t[0] + " \u00d7 " + t[1])); });
      panel.appendChild(ul);
    }
    var rows = subtreeRows(n, MAX_ROWS);
    var shown = rows.length, held = n.size;
    panel.appendChild(el("h3", null, "Memories" + (held > shown ? " (first " + shown + " of " + held + ")" : "")));
    if (n.truncated) panel.appendChild(el("p", { "class": "hint" }, "Entry lists were capped when the page was written."));
    var table = el("table", { id: "entries" });
    var cols = el("colgroup");
    ["c-ins", "c-sg", "c-src", "c-cnt", "c-id"].forEach(function (c) { cols.appendChild(el("col", { "class": c })); });
    table.appendChild(cols);
    var head = el("tr");
    ["instruction", "sub-goal", "source", "count", "id"].forEach(function (h) {
      head.appendChild(el("th", h === "count" ? { "class": "num" } : null, h));
    });
    table.appendChild(head);
    rows.forEach(function (r) {
      var tr = el("tr", { "class": "entry", "data-entry-id": E.id[r] });
      tr.appendChild(cell({ "class": "instruction" }, S.instruction[E.ins[r]]));
      tr.appendChild(cell({ "class": "subgoal" }, S.subgoal[E.sg[r]]));
      tr.appendChild(cell({ "class": "source" }, S.source[E.src[r]]));
      tr.appendChild(el("td", { "class": "num" }, E.cnt[r]));
      tr.appendChild(cell({ "class": "id", title: E.id[r] }, E.id[r]));
      table.appendChild(tr);
    });
    panel.appendChild(table);
  }

  function search(q) {
    var results = document.getElementById("results");
    while (results.firstChild) results.removeChild(results.firstChild);
    state.matches = {};
    q = q.trim().toLowerCase();
    if (!q) { render(); return; }
    var hits = [];
    S.instruction.forEach(function (text, code) {
      if (text.toLowerCase().indexOf(q) >= 0 && data.ins_nodes[code] && data.ins_nodes[code].length) hits.push(code);
    });
    hits.slice(0, 100).forEach(function (code) {
      var where = data.ins_nodes[code];
      var total = where.reduce(function (s, w) { return s + w[1]; }, 0);
      where.forEach(function (w) { state.matches[nodes[w[0]].id] = true; });
      var li = el("li", { "class": "result", "data-instruction": S.instruction[code] }, S.instruction[code]);
      li.appendChild(el("span", { "class": "meta" }, total + " memories in " + where.length + " node" + (where.length > 1 ? "s" : "")));
      li.addEventListener("click", function () {
        var leaf = nodes[where[0][0]];
        select(leaf);
        zoom(leaf.p >= 0 ? nodes[leaf.p] : leaf);
      });
      results.appendChild(li);
    });
    if (!hits.length) results.appendChild(el("li", { "class": "empty" }, "No instruction contains \u201c" + q + "\u201d."));
    render();
  }

  document.getElementById("title").textContent = data.title;
  document.getElementById("summary").textContent = data.n_memories + " memories, " + nodes.length +
    " nodes, depth " + data.max_depth + (data.sources.length ? ", sources: " + data.sources.join(", ") : "");
  document.getElementById("search").addEventListener("input", function (ev) { search(ev.target.value); });
  document.getElementById("reset").addEventListener("click", function () { zoom(nodes[0]); });
  window.addEventListener("resize", render);
  window.echoExplorer = { select: function (id) { select(byId[id]); render(); }, zoom: function (id) { zoom(byId[id]); },
                          search: search, data: data };
  render();
})();
