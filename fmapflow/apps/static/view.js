/* fmapflow view: the page's script (inlined into index.html by fmapflow/apps/view.py).
 *
 * DATA (the JSON script #fmapflow-data): layout (PCA of the D2 descriptors), shapes (mesh,
 * colours, pickable vertices `pick`, their images on every shown shape `images[id]` and the
 * positions `points[vertex]` of the vertices that are images).  One THREE.WebGLRenderer on
 * a fixed full-window canvas draws every viewer in a scissored viewport.
 *
 * window.fmapflowView: {data, viewers, select(si, k), pickAt(si, x, y), project(si, xyz),
 * frames(), ready} -- for scripts and tests; a "fmapflow-pick" event follows each pick.
 */
(function () {
  "use strict";
  const DATA = JSON.parse(document.getElementById("fmapflow-data").textContent);
  const MARK = 0xff00ff;        // marker colour, drawn unlit and on top
  const BACKGROUND = 0xf4f5f7;  // viewer background
  const content = document.getElementById("content");
  const canvas = document.getElementById("gl");

  function el(tag, attrs, parent, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    if (parent) parent.appendChild(e);
    return e;
  }
  function svg(tag, attrs, parent) {
    const e = document.createElementNS("http://www.w3.org/2000/svg", tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (parent) parent.appendChild(e);
    return e;
  }
  function decode(text, Type) {
    const bin = atob(text);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }
  const groupColour = (g) => g < 0 ? "#999999" :
    DATA.group_colours[g % DATA.group_colours.length];

  // -- header, scatter, legends ---------------------------------------------------------------
  const L = DATA.layout;
  const shownIndex = new Map(DATA.shapes.map((s, i) => [s.id, i]));
  el("h1", {}, content, "fmapflow view");
  const meta = el("div", { class: "meta" }, content);
  meta.innerHTML = "";
  el("code", {}, meta, DATA.store);
  meta.appendChild(document.createTextNode(
    ` \u2014 ${DATA.n_shapes} shapes (${DATA.n_network} in the network), ` +
    `${DATA.shapes.length} shown; colours: ` +
    (DATA.colouring === "coseg" ? "co-segmentation labels" :
      `colour field of ${DATA.template} (xyz as RGB) carried by the network`) + "."));
  el("div", { class: "meta" }, content, "Click a shape: the nearest of its " +
    "precomputed points gets a marker, and so do its images on every other shape " +
    "(network point transfer). Drag: rotate, wheel: zoom, right-drag: pan.");
  const status = el("div", { id: "status" }, content);

  const top = el("div", { class: "top" }, content);
  const left = el("div", {}, top);
  el("h2", {}, left, "Collection by descriptor (D2, first two principal components)");
  const W = 480, H = 330, P = 34;
  const plot = svg("svg", { id: "scatter", width: W, height: H, viewBox: `0 0 ${W} ${H}` },
    left);
  const xs = L.x, ys = L.y;
  const span = Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys),
    1e-12);
  const cx = (Math.max(...xs) + Math.min(...xs)) / 2, cy = (Math.max(...ys) + Math.min(...ys)) / 2;
  const scale = Math.min(W - 2 * P, H - 2 * P) / span;
  const sx = (x) => W / 2 + (x - cx) * scale, sy = (y) => H / 2 - (y - cy) * scale;
  svg("line", { class: "axis", x1: P / 2, y1: H - P / 2, x2: W - P / 2, y2: H - P / 2 }, plot);
  svg("line", { class: "axis", x1: P / 2, y1: H - P / 2, x2: P / 2, y2: P / 2 }, plot);
  const pc = (k) => `PC${k + 1} (${Math.round(100 * L.explained[k])}% of the variance)`;
  svg("text", { x: W - P / 2, y: H - 4, "text-anchor": "end" }, plot).textContent = pc(0);
  const t2 = svg("text", { x: 12, y: P / 2, "text-anchor": "end",
    transform: `rotate(-90 12 ${P / 2})` }, plot);
  t2.textContent = pc(1);
  const tip = el("div", { id: "tip" }, document.body);
  L.ids.forEach((id, i) => {
    const shown = shownIndex.has(id);
    const c = svg("circle", { cx: sx(xs[i]), cy: sy(ys[i]), r: shown ? 6 : 4.5,
      fill: groupColour(L.group[i]), "data-id": id,
      class: (shown ? "shown " : "") + (L.in_network[i] ? "" : "out") }, plot);
    const label = `${id} (group ${L.group[i]}${L.in_network[i] ? "" : ", not in the network"})`;
    svg("title", {}, c).textContent = label;
    c.addEventListener("mouseenter", (e) => {
      tip.textContent = label; tip.style.display = "block";
      tip.style.left = `${e.clientX + 12}px`; tip.style.top = `${e.clientY + 10}px`;
    });
    c.addEventListener("mouseleave", () => { tip.style.display = "none"; });
    c.addEventListener("click", () => {
      if (!shown) return;
      const v = viewers[shownIndex.get(id)];
      v.box.scrollIntoView({ behavior: "smooth", block: "center" });
      v.box.classList.add("flash");
      setTimeout(() => v.box.classList.remove("flash"), 1200);
    });
  });
  const legends = el("div", { class: "legend" }, top);
  el("h2", {}, legends, "Level-1 groups");
  const groups = el("div", {}, legends);
  const nGroups = Math.max(0, ...L.group) + 1;
  for (let g = 0; g < Math.min(nGroups, 40); g++) {
    el("span", { class: "sw", style: `background:${groupColour(g)}` }, groups);
    groups.appendChild(document.createTextNode(String(g)));
  }
  if (DATA.parts.length) {
    el("h2", {}, legends, "Parts (co-segmentation)");
    const parts = el("div", {}, legends);
    for (const p of DATA.parts) {
      el("span", { class: "sw", style: `background:${p.colour}` }, parts);
      parts.appendChild(document.createTextNode(p.name));
    }
  }

  // -- viewers --------------------------------------------------------------------------------
  el("h2", {}, content, "Shapes");
  const grid = el("div", { id: "viewers" }, content);
  let renderer = null;
  try {
    THREE.ColorManagement.enabled = false;  // colours as given: no sRGB round trip
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true, alpha: true,
      preserveDrawingBuffer: true });
    renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    renderer.autoClear = false;
  } catch (err) {
    status.textContent = `WebGL is not available in this browser (${err}); the 3-D viewers ` +
      "cannot be drawn.";
  }

  function geometry(s) {
    const V = decode(s.vertices, Float32Array), F = decode(s.faces, Uint32Array);
    const C = decode(s.colours, Uint8Array), perFace = s.colour_on === "face";
    const nf = F.length / 3, pos = new Float32Array(nf * 9), col = new Float32Array(nf * 9);
    for (let f = 0; f < nf; f++) {
      for (let c = 0; c < 3; c++) {
        const v = F[3 * f + c], o = 9 * f + 3 * c, src = perFace ? 3 * f : 3 * v;
        for (let k = 0; k < 3; k++) {
          pos[o + k] = V[3 * v + k];
          col[o + k] = C[src + k] / 255;
        }
      }
    }
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(pos, 3));
    g.setAttribute("color", new THREE.BufferAttribute(col, 3));
    g.computeVertexNormals();
    g.computeBoundingSphere();
    return g;
  }

  let dirty = true, frames = 0;
  const viewers = DATA.shapes.map((s, i) => {
    const box = el("div", { class: "viewer", "data-shape": s.id, "data-index": i }, grid);
    const head = el("div", { class: "head" }, box);
    el("span", { class: "swatch", style: `background:${groupColour(s.group)}` }, head);
    el("b", {}, head, s.id);
    if (s.id === DATA.template && DATA.colouring !== "coseg") {
      el("span", { class: "badge" }, head, "template");
    }
    head.appendChild(document.createTextNode(` \u00b7 group ${s.group} \u00b7 ${s.n_faces} faces` +
      (s.shown_faces < s.n_faces ? ` (${s.shown_faces} shown)` : "")));
    head.title = head.textContent;
    const view = el("div", { class: "view" }, box);
    const foot = el("div", { class: "foot" }, box, "\u00a0");
    const v = { index: i, id: s.id, data: s, box, view, foot, frames: 0 };
    if (!renderer) return v;
    const g = geometry(s);
    const mesh = new THREE.Mesh(g, new THREE.MeshLambertMaterial({ vertexColors: true,
      side: THREE.DoubleSide }));
    const scene = new THREE.Scene();
    scene.add(mesh);
    // intensities over pi: three.js's Lambert term divides by pi
    scene.add(new THREE.AmbientLight(0xffffff, 1.6));
    const { center, radius } = g.boundingSphere;
    const camera = new THREE.PerspectiveCamera(35, 300 / 280, radius / 100, radius * 100);
    const light = new THREE.DirectionalLight(0xffffff, 1.7);
    light.position.set(0.3, 0.6, 1);
    camera.add(light);
    scene.add(camera);
    const az = 35 * Math.PI / 180, el_ = 22 * Math.PI / 180;
    const dist = radius / Math.sin((35 / 2) * Math.PI / 180) * 1.02;
    camera.position.set(center.x + dist * Math.sin(az) * Math.cos(el_),
      center.y + dist * Math.sin(el_), center.z + dist * Math.cos(az) * Math.cos(el_));
    camera.up.set(0, 1, 0);
    camera.lookAt(center);
    const controls = new THREE.OrbitControls(camera, view);
    controls.target.copy(center);
    controls.update();
    controls.addEventListener("change", () => { dirty = true; });
    const marker = new THREE.Mesh(new THREE.SphereGeometry(radius * 0.035, 20, 14),
      new THREE.MeshBasicMaterial({ color: MARK, depthTest: false, depthWrite: false }));
    marker.renderOrder = 11;
    marker.add(new THREE.Mesh(new THREE.SphereGeometry(radius * 0.05, 20, 14),
      new THREE.MeshBasicMaterial({ color: 0x000000, depthTest: false, depthWrite: false })));
    marker.children[0].renderOrder = 10;  // a black rim, drawn first
    marker.visible = false;
    scene.add(marker);
    const pickXYZ = s.pick.map((vert) => s.points[String(vert)]);
    Object.assign(v, { mesh, scene, camera, controls, marker, pickXYZ });
    let down = null;
    view.addEventListener("pointerdown", (e) => {
      down = { x: e.clientX, y: e.clientY, t: performance.now(), button: e.button };
    });
    view.addEventListener("pointerup", (e) => {
      if (down && down.button === 0 && Math.hypot(e.clientX - down.x, e.clientY - down.y) < 5 &&
          performance.now() - down.t < 800) {
        pickAt(i, e.clientX, e.clientY);
      }
      down = null;
    });
    return v;
  });

  // -- picking --------------------------------------------------------------------------------
  const raycaster = renderer ? new THREE.Raycaster() : null;
  function pickAt(si, clientX, clientY) {
    const v = viewers[si];
    if (!v.mesh) return null;
    const r = v.view.getBoundingClientRect();
    const ndc = new THREE.Vector2(2 * (clientX - r.left) / r.width - 1,
      1 - 2 * (clientY - r.top) / r.height);
    raycaster.setFromCamera(ndc, v.camera);
    const hit = raycaster.intersectObject(v.mesh, false)[0];
    if (!hit) return null;
    let best = 0, bestD = Infinity;
    v.pickXYZ.forEach((p, k) => {
      const d = (p[0] - hit.point.x) ** 2 + (p[1] - hit.point.y) ** 2 + (p[2] - hit.point.z) ** 2;
      if (d < bestD) { bestD = d; best = k; }
    });
    return select(si, best, [hit.point.x, hit.point.y, hit.point.z]);
  }

  let last = null;
  function select(si, k, hitPoint) {
    const src = viewers[si];
    const vertex = src.data.pick[k];
    const images = {};
    for (const t of viewers) {
      const img = src.data.images[t.id][k];
      images[t.id] = img;
      t.box.classList.toggle("source", t.index === si);
      t.box.dataset.marker = String(img);
      t.foot.textContent = t.index === si ? `picked vertex ${vertex}` :
        `image of ${src.id}:${vertex} \u2192 vertex ${img}`;
      if (t.marker) {
        const p = t.data.points[String(img)];
        t.marker.position.set(p[0], p[1], p[2]);
        t.marker.visible = true;
      }
    }
    last = { source: src.id, index: k, vertex, images, hit: hitPoint || null };
    dirty = true;
    document.dispatchEvent(new CustomEvent("fmapflow-pick", { detail: last }));
    return last;
  }

  function project(si, xyz) {
    const v = viewers[si], r = v.view.getBoundingClientRect();
    const p = new THREE.Vector3(xyz[0], xyz[1], xyz[2]).project(v.camera);
    return [r.left + (p.x + 1) / 2 * r.width, r.top + (1 - p.y) / 2 * r.height];
  }

  // -- drawing --------------------------------------------------------------------------------
  function draw() {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    const size = renderer.getSize(new THREE.Vector2());
    if (size.x !== w || size.y !== h) renderer.setSize(w, h, false);
    renderer.setScissorTest(false);
    renderer.setClearColor(0xffffff, 0);
    renderer.clear();
    renderer.setScissorTest(true);
    renderer.setClearColor(BACKGROUND, 1);
    for (const v of viewers) {
      const r = v.view.getBoundingClientRect();
      if (r.bottom < 0 || r.top > h || r.right < 0 || r.left > w) continue;
      const bottom = h - r.bottom;
      renderer.setViewport(r.left, bottom, r.width, r.height);
      renderer.setScissor(r.left, bottom, r.width, r.height);
      renderer.clear();
      v.camera.aspect = r.width / r.height;
      v.camera.updateProjectionMatrix();
      renderer.render(v.scene, v.camera);
      v.frames++;
    }
    frames++;
  }
  function loop() {
    if (dirty) { dirty = false; draw(); }
    requestAnimationFrame(loop);
  }
  if (renderer) {
    window.addEventListener("scroll", () => { dirty = true; }, { passive: true });
    window.addEventListener("resize", () => { dirty = true; });
    requestAnimationFrame(loop);
  }

  window.fmapflowView = {
    data: DATA, viewers, select, pickAt, project,
    frames: () => frames, last: () => last, webgl: !!renderer, ready: true,
  };
})();
