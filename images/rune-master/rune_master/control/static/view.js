// The rune view: the experiments list, and one experiment drawn on a canvas, live or replayed.
// Hand-written, no framework, nothing fetched but this server's own API (CSP default-src 'self').
// Authentication is the HttpOnly cookie the sign-in form set: this script never sees the token.
// Frames are rune_master/view/frames.py's: a full frame, then deltas; positions in cm.
'use strict';
(() => {
  const HEADERS = {'X-Rune-View': '1'};  // required on calls that change anything (auth.py)
  const COLOURS = {m: '#1f77b4', w: '#ff7f0e', a: '#2ca02c', f: '#d62728'};
  const NAMES = {m: 'moving', w: 'waiting', a: 'arrived', f: 'failed'};
  const TRAIL = 40;       // positions per trail
  const KEYFRAME = 50;    // replay: a saved state every KEYFRAME steps, for seeking
  const HISTORY = 120;    // replay: steps of a pair's loss shown
  const WINDOWS_KEPT = 6; // replay: windows of frames the page keeps

  const $ = (id) => document.getElementById(id);
  const say = (id, v) => { const el = $(id); if (el) el.textContent = v; };

  async function request(method, path) {
    const r = await fetch(path, {method, credentials: 'same-origin', headers: HEADERS,
                                 cache: 'no-store'});
    if (r.status === 401) {
      say('view-message', 'Signed out: reload the page to sign in again.');
      say('list-message', 'Signed out: reload the page to sign in again.');
      throw new Error('401');
    }
    if (!r.ok) throw new Error(`${method} ${path}: ${r.status} ${await r.text()}`);
    return r.json();
  }

  // -- the experiments ---------------------------------------------------------------------------
  function listPage() {
    const body = document.querySelector('#experiments tbody');
    const cell = (row, value) => { const td = document.createElement('td');
      td.textContent = value; row.appendChild(td); return td; };
    async function refresh() {
      let runs;
      try { runs = await request('GET', '/v1/experiments'); } catch (e) { return; }
      body.replaceChildren();
      for (const r of runs) {
        const row = document.createElement('tr');
        const a = document.createElement('a');
        a.href = `/v1/experiments/${encodeURIComponent(r.id)}/view`;
        a.textContent = r.id;
        cell(row, '').appendChild(a);
        cell(row, r.state ?? '');
        cell(row, r.step ?? '');
        cell(row, typeof r.emulated_s === 'number' ? r.emulated_s.toFixed(2) : '');
        cell(row, r.robots_arrived ?? '');
        cell(row, r.results ?? '');
        body.appendChild(row);
      }
      if (!runs.length) say('list-message', 'No experiments on this master yet.');
    }
    refresh();
    setInterval(refresh, 2000);
  }

  // -- one step of the world, as the frames build it ---------------------------------------------
  class World {
    constructor(scene) {
      this.scene = scene;
      this.n = scene.robots.length;
      this.levels = scene.loss_levels;
      this.xs = new Float64Array(this.n).fill(NaN);  // metres
      this.ys = new Float64Array(this.n).fill(NaN);
      this.st = new Array(this.n).fill('w');
      this.links = new Map();  // i * n + j (i < j) → loss level
      this.ob = [];            // moving obstacles' centres, metres, flat
      this.trails = Array.from({length: this.n}, () => []);
      this.step = -1; this.t = 0; this.rtf = null; this.info = {}; this.ended = false;
      this.watch = null;
      this.plans = new Map();  // robot → its planned trajectory [t, x, y, …] (s, m), if known
    }
    setPlans(byRobot) {
      for (const i in byRobot || {}) {
        const p = byRobot[i];
        if (p.length) this.plans.set(Number(i), p.map((v) => v / 100));
        else this.plans.delete(Number(i));
      }
    }
    apply(f) {
      if (f.info) Object.assign(this.info, f.info);
      if (f.f === 'info') return false;
      if (f.f === 'end') { this.ended = true; return false; }
      const n = this.n;
      if (f.f === 'full') {
        for (let i = 0; i < n; i++) this.place(i, f.xy[2 * i], f.xy[2 * i + 1]);
        this.st = f.st.split('');
        this.links.clear();
        this.addLinks(f.ln);
        this.ob = (f.ob || []).map((v) => (v === null ? NaN : v / 100));
        if (f.tr) this.trails = f.tr.map((p) => p.map((v) => v / 100));
        else this.resetTrails();
        this.plans.clear();
        this.setPlans(f.pl);
      } else {
        const mv = f.mv || [];
        for (let k = 0; k < mv.length; k += 3) {
          this.place(mv[k], mv[k + 1], mv[k + 2]);
          this.pushTrail(mv[k]);
        }
        const st = f.st || [];
        for (let k = 0; k < st.length; k += 2) this.st[st[k]] = st[k + 1];
        const ob = f.ob || [];
        for (let k = 0; k < ob.length; k += 3) {
          this.ob[2 * ob[k]] = ob[k + 1] / 100; this.ob[2 * ob[k] + 1] = ob[k + 2] / 100;
        }
        this.addLinks(f.la);
        for (const p of f.lr || []) this.links.delete(p);
        this.setPlans(f.pl);
      }
      if (f.watch) this.watch = f.watch;
      this.step = f.k; this.t = f.t; this.rtf = f.rtf;
      return true;
    }
    addLinks(byLevel) {  // {level: [pair number i·n + j, …]}
      for (const q in byLevel || {}) {
        const level = Number(q);
        for (const p of byLevel[q]) this.links.set(p, level);
      }
    }
    place(i, x, y) {
      this.xs[i] = x === null ? NaN : x / 100;
      this.ys[i] = y === null ? NaN : y / 100;
    }
    pushTrail(i) {
      const tr = this.trails[i];
      if (Number.isNaN(this.xs[i])) return;
      tr.push(this.xs[i], this.ys[i]);
      if (tr.length > 2 * TRAIL) tr.splice(0, tr.length - 2 * TRAIL);
    }
    resetTrails() {
      this.trails = Array.from({length: this.n}, (_, i) =>
        (Number.isNaN(this.xs[i]) ? [] : [this.xs[i], this.ys[i]]));
    }
    save() {
      return {xs: this.xs.slice(), ys: this.ys.slice(), st: this.st.slice(),
              links: new Map(this.links), ob: this.ob.slice(), info: {...this.info},
              step: this.step, t: this.t, rtf: this.rtf, watch: this.watch,
              plans: new Map(this.plans)};
    }
    restore(s) {
      this.xs = s.xs.slice(); this.ys = s.ys.slice(); this.st = s.st.slice();
      this.links = new Map(s.links); this.ob = s.ob.slice(); this.info = {...s.info};
      this.step = s.step; this.t = s.t; this.rtf = s.rtf; this.watch = s.watch;
      this.plans = new Map(s.plans);
    }
    level(i, j) {
      const [a, b] = i < j ? [i, j] : [j, i];
      return this.links.get(a * this.n + b);
    }
  }

  // -- drawing -------------------------------------------------------------------------------------
  function lossColour(q, levels) {
    return `hsl(${Math.round(120 * (1 - q / levels))}, 80%, 40%)`;
  }

  class Painter {
    constructor(canvas, scene) {
      this.canvas = canvas;
      this.ctx = canvas.getContext('2d');
      this.scene = scene;
      this.resize();
    }
    resize() {
      const dpr = window.devicePixelRatio || 1;
      const w = Math.max(100, Math.round(this.canvas.clientWidth * dpr));
      const h = Math.max(100, Math.round(this.canvas.clientHeight * dpr));
      if (this.canvas.width !== w) this.canvas.width = w;
      if (this.canvas.height !== h) this.canvas.height = h;
      const [x0, y0, x1, y1] = this.scene.bounds;
      this.s = Math.min(w / (x1 - x0), h / (y1 - y0));
      this.ox = (w - (x1 - x0) * this.s) / 2 - x0 * this.s;
      this.oy = (h - (y1 - y0) * this.s) / 2 + y1 * this.s;
      this.dpr = dpr;
    }
    X(x) { return this.ox + x * this.s; }
    Y(y) { return this.oy - y * this.s; }
    radius(i) { return Math.max(this.scene.robots[i].radius * this.s, 3 * this.dpr); }

    draw(world, show, selected) {
      const c = this.ctx, sc = this.scene, n = world.n, dpr = this.dpr;
      c.setTransform(1, 0, 0, 1, 0, 0);
      c.fillStyle = '#fff';
      c.fillRect(0, 0, this.canvas.width, this.canvas.height);
      this.obstacles(world);
      if (show.range) {
        c.beginPath();
        const r = sc.visual_range * this.s;
        for (let i = 0; i < n; i++) {
          if (Number.isNaN(world.xs[i]) || world.st[i] === 'a') continue;
          c.moveTo(this.X(world.xs[i]) + r, this.Y(world.ys[i]));
          c.arc(this.X(world.xs[i]), this.Y(world.ys[i]), r, 0, 2 * Math.PI);
        }
        c.fillStyle = 'rgba(31, 119, 180, 0.05)'; c.fill();
        c.strokeStyle = 'rgba(31, 119, 180, 0.35)'; c.lineWidth = dpr; c.stroke();
      }
      if (show.links) this.links(world);
      if (show.plans) {
        const straight = new Path2D(), planned = new Path2D();
        for (let i = 0; i < n; i++) {
          if (Number.isNaN(world.xs[i]) || world.st[i] === 'a' || world.st[i] === 'f') continue;
          const plan = world.plans.get(i);
          if (plan) {  // the robot's own trajectory, from where it is on
            planned.moveTo(this.X(world.xs[i]), this.Y(world.ys[i]));
            for (let w = 0; w < plan.length; w += 3) {
              if (plan[w] > world.t) planned.lineTo(this.X(plan[w + 1]), this.Y(plan[w + 2]));
            }
          } else {  // not known here: the straight way to its destination
            const [dx, dy] = sc.robots[i].destination;
            straight.moveTo(this.X(world.xs[i]), this.Y(world.ys[i]));
            straight.lineTo(this.X(dx), this.Y(dy));
          }
        }
        c.setLineDash([4 * dpr, 4 * dpr]);
        c.lineWidth = dpr;
        c.strokeStyle = 'rgba(0, 0, 0, 0.3)'; c.stroke(straight);
        c.lineWidth = 1.5 * dpr;
        c.strokeStyle = 'rgba(123, 44, 191, 0.7)'; c.stroke(planned);
        c.setLineDash([]);
        c.lineWidth = dpr;
        c.beginPath();
        const m = 3 * dpr;
        for (const r of sc.robots) {
          const x = this.X(r.destination[0]), y = this.Y(r.destination[1]);
          c.moveTo(x - m, y - m); c.lineTo(x + m, y + m); c.moveTo(x - m, y + m); c.lineTo(x + m, y - m);
        }
        c.strokeStyle = 'rgba(0, 0, 0, 0.45)'; c.stroke();
      }
      if (show.trails) this.trails(world);
      for (const code of 'mwaf') {  // one path per state colour
        c.beginPath();
        for (let i = 0; i < n; i++) {
          if (world.st[i] !== code || Number.isNaN(world.xs[i])) continue;
          const x = this.X(world.xs[i]), y = this.Y(world.ys[i]), r = this.radius(i);
          c.moveTo(x + r, y);
          c.arc(x, y, r, 0, 2 * Math.PI);
        }
        c.fillStyle = COLOURS[code]; c.fill();
      }
      for (const [k, i] of selected.entries()) {
        if (Number.isNaN(world.xs[i])) continue;
        c.beginPath();
        c.arc(this.X(world.xs[i]), this.Y(world.ys[i]), this.radius(i) + 3 * dpr, 0, 2 * Math.PI);
        c.strokeStyle = k === 0 ? '#000' : '#7b2cbf'; c.lineWidth = 2 * dpr; c.stroke();
      }
      if (selected.length === 2) {
        const [a, b] = selected;
        c.beginPath();
        c.moveTo(this.X(world.xs[a]), this.Y(world.ys[a]));
        c.lineTo(this.X(world.xs[b]), this.Y(world.ys[b]));
        c.strokeStyle = '#7b2cbf'; c.lineWidth = 2 * dpr; c.stroke();
      }
      if (show.labels) {
        c.font = `${11 * dpr}px sans-serif`;
        c.fillStyle = '#222';
        c.textBaseline = 'bottom';
        for (let i = 0; i < n; i++) {
          if (Number.isNaN(world.xs[i])) continue;
          const r = this.radius(i);
          c.fillText(sc.robots[i].id, this.X(world.xs[i]) + r * 0.8 + 2 * dpr,
                     this.Y(world.ys[i]) - r * 0.8);
        }
      }
    }
    obstacles(world) {
      const c = this.ctx;
      for (const o of this.scene.obstacles) {
        let x = o.x, y = o.y;
        if (o.moving !== null && world.ob.length > 2 * o.moving) {
          x = world.ob[2 * o.moving]; y = world.ob[2 * o.moving + 1];
        }
        c.beginPath();
        if (o.kind === 'circle') {
          c.arc(this.X(x), this.Y(y), o.radius * this.s, 0, 2 * Math.PI);
        } else if (o.kind === 'box') {
          const a = -o.angle_deg * Math.PI / 180;  // counter-clockwise in the field, y flipped here
          const cos = Math.cos(a), sin = Math.sin(a);
          const w = o.width * this.s / 2, h = o.height * this.s / 2;
          const cx = this.X(x), cy = this.Y(y);
          [[-w, -h], [w, -h], [w, h], [-w, h]].forEach(([u, v], k) => {
            const px = cx + u * cos - v * sin, py = cy + u * sin + v * cos;
            if (k) c.lineTo(px, py); else c.moveTo(px, py);
          });
          c.closePath();
        } else {
          o.points.forEach(([px, py], k) => {
            if (k) c.lineTo(this.X(px), this.Y(py)); else c.moveTo(this.X(px), this.Y(py));
          });
          c.closePath();
        }
        c.fillStyle = o.moving !== null ? '#b08d6e' : '#8c8c8c';
        c.fill();
      }
    }
    links(world) {
      const c = this.ctx, n = world.n, levels = world.levels;
      const paths = Array.from({length: levels + 1}, () => []);
      for (const [key, q] of world.links) paths[q].push(key);
      // thousands of links would hide the robots: the more there are, the fainter; bad ones
      // fainter and thinner than good ones
      const dense = Math.min(1, 600 / Math.max(1, world.links.size));
      paths.forEach((keys, q) => {
        c.globalAlpha = Math.max(0.08, (0.7 - 0.35 * q / levels) * dense);
        c.lineWidth = this.dpr * (q < levels / 2 ? 1.5 : 1);
        if (!keys.length) return;
        c.beginPath();
        for (const key of keys) {
          const i = Math.floor(key / n), j = key - i * n;
          if (Number.isNaN(world.xs[i]) || Number.isNaN(world.xs[j])) continue;
          c.moveTo(this.X(world.xs[i]), this.Y(world.ys[i]));
          c.lineTo(this.X(world.xs[j]), this.Y(world.ys[j]));
        }
        c.strokeStyle = lossColour(q, levels);
        c.stroke();
      });
      c.globalAlpha = 1;
    }
    trails(world) {
      const c = this.ctx, buckets = 4;
      c.lineWidth = 1.5 * this.dpr;
      c.strokeStyle = '#345';
      for (let b = 0; b < buckets; b++) {  // older quarters fainter: one path each
        c.beginPath();
        for (const tr of world.trails) {
          const m = tr.length / 2;
          if (m < 2) continue;
          const from = Math.floor(b * (m - 1) / buckets), to = Math.floor((b + 1) * (m - 1) / buckets);
          for (let p = from; p <= to; p++) {
            const x = this.X(tr[2 * p]), y = this.Y(tr[2 * p + 1]);
            if (p === from) c.moveTo(x, y); else c.lineTo(x, y);
          }
        }
        c.globalAlpha = 0.12 + 0.5 * (b + 1) / buckets;
        c.stroke();
      }
      c.globalAlpha = 1;
    }
    hit(world, cx, cy) {  // the robot under a point (canvas pixels), or -1
      let best = -1, bestD = Infinity;
      for (let i = 0; i < world.n; i++) {
        if (Number.isNaN(world.xs[i])) continue;
        const d = Math.hypot(this.X(world.xs[i]) - cx, this.Y(world.ys[i]) - cy);
        if (d <= this.radius(i) + 4 * this.dpr && d < bestD) { best = i; bestD = d; }
      }
      return best;
    }
  }

  function chart(canvas, steps, series) {  // series: [{values (0..1), colour, dash}]
    const c = canvas.getContext('2d'), w = canvas.width, h = canvas.height;
    c.clearRect(0, 0, w, h);
    c.strokeStyle = '#ddd'; c.lineWidth = 1;
    c.strokeRect(0.5, 0.5, w - 1, h - 1);
    if (steps.length < 2) return;
    const k0 = steps[0], k1 = steps[steps.length - 1];
    for (const s of series) {
      c.beginPath();
      s.values.forEach((v, p) => {
        const x = 2 + (w - 4) * (steps[p] - k0) / Math.max(1, k1 - k0);
        const y = h - 2 - (h - 4) * Math.min(1, Math.max(0, v));
        if (p) c.lineTo(x, y); else c.moveTo(x, y);
      });
      c.setLineDash(s.dash ? [4, 3] : []);
      c.strokeStyle = s.colour; c.lineWidth = 1.5; c.stroke();
    }
    c.setLineDash([]);
  }

  // -- one experiment --------------------------------------------------------------------------------
  async function viewPage() {
    const base = window.location.pathname.replace(/\/+$/, '');  // /v1/experiments/ID/view
    const expBase = base.replace(/\/view$/, '');
    const rv = window.runeView = {
      mode: null, ready: false, step: -1, t: 0, paused: false, state: null, frames: 0, bytes: 0,
      lastFrameBytes: 0, drawMs: 0, drawMsMax: 0, drawMsMean: 0, draws: 0, error: null,
    };
    let scene;
    try {
      scene = await request('GET', `${base}/scene`);
    } catch (e) { rv.error = String(e); say('view-message', String(e)); return; }
    rv.mode = scene.mode;
    document.body.classList.add(scene.mode);
    say('title', `${scene.experiment} · ${scene.name}`);
    say('s-robots', scene.robots.length);
    const world = new World(scene);
    const painter = new Painter($('world'), scene);
    const show = {};
    const readShow = () => {
      for (const k of ['links', 'trails', 'plans', 'range', 'labels']) show[k] = $(`show-${k}`).checked;
    };
    readShow();
    let selected = [];
    let drawSum = 0;

    Object.defineProperty(rv, 'robots', {get: () => scene.robots.map((r, i) => ({
      id: r.id, x: world.xs[i], y: world.ys[i], state: NAMES[world.st[i]],
      px: painter.X(world.xs[i]), py: painter.Y(world.ys[i]), pr: painter.radius(i)}))});
    Object.defineProperty(rv, 'links', {get: () => {
      const out = [];
      for (const [key, q] of world.links) {
        const i = Math.floor(key / world.n);
        out.push([scene.robots[i].id, scene.robots[key - i * world.n].id, q / world.levels]);
      }
      return out;
    }});
    Object.defineProperty(rv, 'faults', {get: () => world.info.faults || []});
    Object.defineProperty(rv, 'plans', {get: () => Object.fromEntries(
      [...world.plans].map(([i, p]) => [scene.robots[i].id, p]))});
    Object.defineProperty(rv, 'selected', {get: () => selected.map((i) => scene.robots[i].id)});

    let pending = false;
    function draw() {
      pending = false;
      const t0 = performance.now();
      painter.draw(world, show, selected);
      const ms = performance.now() - t0;
      rv.drawMs = ms; rv.draws += 1; drawSum += ms;
      rv.drawMsMax = Math.max(rv.drawMsMax, ms); rv.drawMsMean = drawSum / rv.draws;
      const got = scene.mode === 'live' ? `${rv.frames} frames, last ${rv.lastFrameBytes} B; `
        : `${rv.frames} frames; `;
      say('perf', `${got}draw ${ms.toFixed(1)} ms (mean ${rv.drawMsMean.toFixed(1)}, ` +
                  `max ${rv.drawMsMax.toFixed(1)}) for ${world.links.size} links`);
    }
    function schedule() {  // at most one draw per animation frame, however many frames came
      if (pending) return;
      pending = true;
      requestAnimationFrame(draw);
      setTimeout(() => { if (pending) draw(); }, 200);  // a hidden tab gets no animation frames
    }
    rv.draw = draw;

    function status() {
      const info = world.info;
      rv.step = world.step; rv.t = world.t;
      rv.state = info.state || (scene.mode === 'replay' ? scene.state : null);
      rv.paused = !!info.paused;
      say('s-step', world.step);
      say('s-t', world.t.toFixed(2));
      say('s-rtf', world.rtf == null ? '–' : world.rtf.toFixed(2));
      say('s-overruns', info.overruns ?? 0);
      say('s-late', info.late ?? 0);
      say('s-arrived', world.st.filter((s) => s === 'a').length);
      say('s-collisions', info.collisions ?? 0);
      const state = $('s-state');
      const label = rv.paused ? 'paused' : (rv.state || '–');
      state.textContent = label;
      state.className = `state ${label}`;
      const faults = $('faults');
      faults.replaceChildren();
      for (const f of info.faults || []) {
        const span = document.createElement('span'); span.textContent = f; faults.appendChild(span);
      }
      if (scene.mode === 'live') {
        $('pause').disabled = rv.state !== 'running';
        $('resume').disabled = rv.state !== 'paused';
        $('stop').disabled = !['running', 'paused', 'starting'].includes(rv.state);
      }
    }

    // the pair panel
    let pairAsked = 0;
    function pairPanel() {
      const names = selected.map((i) => scene.robots[i].id);
      say('pair-names', names.length === 2 ? `${names[0]} ↔ ${names[1]}`
        : names.length ? `${names[0]}: click a second robot` : 'Click two robots.');
      const rows = document.querySelector('#pair-now tbody');
      $('pair-chart').classList.toggle('empty', selected.length !== 2);
      if (selected.length !== 2) { rows.replaceChildren(); chart($('pair-chart'), [], []); return; }
      const [a, b] = selected;
      const dist = Math.hypot(world.xs[a] - world.xs[b], world.ys[a] - world.ys[b]);
      const table = (pairs) => {
        rows.replaceChildren();
        for (const [k, v] of pairs) {
          const tr = document.createElement('tr');
          for (const x of [k, v]) { const td = document.createElement('td'); td.textContent = x; tr.appendChild(td); }
          rows.appendChild(tr);
        }
      };
      if (scene.mode === 'live') {
        const now = Date.now();
        if (now - pairAsked < 400) return;
        pairAsked = now;
        request('GET', `${base}/pair/${encodeURIComponent(names[0])}/${encodeURIComponent(names[1])}`)
          .then((p) => {
            const last = (s) => (s && s.loss.length ? s.loss.length - 1 : -1);
            const fmt = (s, name, f) => (last(s) < 0 ? '–' : f(s[name][last(s)]));
            const pct = (v) => `${(100 * v).toFixed(1)} %`;
            const ms = (v) => `${v.toFixed(1)} ms`;
            const bw = (v) => `${(v / 1e6).toFixed(2)} Mb/s`;
            table([['distance', `${dist.toFixed(2)} m`],
                   ['loss →', fmt(p.ab, 'loss', pct)], ['loss ←', fmt(p.ba, 'loss', pct)],
                   ['delay →', fmt(p.ab, 'delay_ms', ms)], ['delay ←', fmt(p.ba, 'delay_ms', ms)],
                   ['jitter →', fmt(p.ab, 'jitter_ms', ms)], ['jitter ←', fmt(p.ba, 'jitter_ms', ms)],
                   ['bandwidth →', fmt(p.ab, 'bandwidth_bps', bw)],
                   ['bandwidth ←', fmt(p.ba, 'bandwidth_bps', bw)]]);
            if (p.ab) {
              const dmax = Math.max(1, ...p.ab.delay_ms, ...p.ba.delay_ms);
              chart($('pair-chart'), p.steps, [
                {values: p.ab.loss, colour: '#d62728'}, {values: p.ba.loss, colour: '#d62728', dash: true},
                {values: p.ab.delay_ms.map((v) => v / dmax), colour: '#1f77b4'},
                {values: p.ba.delay_ms.map((v) => v / dmax), colour: '#1f77b4', dash: true}]);
              say('pair-note', `red: loss 0–100 %, blue: delay 0–${dmax.toFixed(0)} ms; ` +
                               `dashed: ${names[1]} → ${names[0]}; last ${p.steps.length} steps`);
            }
          }).catch(() => {});
      } else {
        const hist = replayPairHistory(a, b);
        const q = world.level(a, b);
        const rowsNow = [['distance', `${dist.toFixed(2)} m`],
                         ['loss (worse way)', q === undefined ? 'no link' : `${(100 * q / world.levels).toFixed(0)} %`]];
        const w = world.watch, wp = replayWatch;
        if (w && wp && names.includes(wp[0]) && names.includes(wp[1])) {
          rowsNow.push([`delay ${wp[0]}→${wp[1]}`, `${w.delay_ms.toFixed(1)} ms`],
                       [`jitter ${wp[0]}→${wp[1]}`, `${w.jitter_ms.toFixed(1)} ms`],
                       [`bandwidth ${wp[0]}→${wp[1]}`, `${(w.bandwidth_bps / 1e6).toFixed(2)} Mb/s`]);
        }
        table(rowsNow);
        chart($('pair-chart'), hist.steps, [{values: hist.loss, colour: '#d62728'}]);
        say('pair-note', `red: loss 0–100 % (no link: 100 %), last ${hist.steps.length} steps; ` +
                         'recomputed by the WLAN model from the logged positions');
      }
    }

    $('world').addEventListener('click', (ev) => {
      const rect = ev.target.getBoundingClientRect();
      const i = painter.hit(world, (ev.clientX - rect.left) * painter.dpr, (ev.clientY - rect.top) * painter.dpr);
      if (i < 0) return;
      selected = selected.length >= 2 || selected.includes(i) ? [i] : [...selected, i];
      pairAsked = 0;
      pairPanel(); schedule();
    });
    rv.select = (a, b) => {
      selected = [a, b].filter((x) => x != null).map((id) => scene.robots.findIndex((r) => r.id === id));
      pairAsked = 0; pairPanel(); schedule();
    };
    for (const k of ['links', 'trails', 'plans', 'range', 'labels']) {
      $(`show-${k}`).addEventListener('change', () => { readShow(); schedule(); });
    }
    window.addEventListener('resize', () => { painter.resize(); schedule(); });

    // -- replay: windows of frames, fetched as the slider reaches them, a few kept
    // (replay.py: each window starts with a full frame, with the trails and the run's info)
    const W = scene.window || 1, total = (scene.steps || 0) + 1;
    const windows = new Map(), asked = new Map();  // window → its frames made ready / the request
    const replayWatch = scene.watch_pair || null;
    let wanted = 0;
    function prepare(body) {  // one pass: keyframes, every frame's positions, the first's trails
      const scratch = new World(scene);
      const win = {start: body.start, frames: body.frames, keyframes: [], positions: [], trail: []};
      for (let q = 0; q < win.frames.length; q++) {
        scratch.apply(win.frames[q]);
        const pos = new Float32Array(2 * scratch.n);
        for (let i = 0; i < scratch.n; i++) { pos[2 * i] = scratch.xs[i]; pos[2 * i + 1] = scratch.ys[i]; }
        win.positions.push(pos);
        if (q === 0) win.trail = scratch.trails.map((t) => t.slice());
        if (q % KEYFRAME === 0) win.keyframes.push(scratch.save());
      }
      return win;
    }
    function load(w) {
      if (windows.has(w)) return Promise.resolve(windows.get(w));
      if (!asked.has(w)) {
        asked.set(w, request('GET', `${base}/frames?window=${w}`).then((body) => {
          windows.set(w, prepare(body));
          const far = [...windows.keys()].sort((x, y) => Math.abs(y - w) - Math.abs(x - w));
          while (windows.size > WINDOWS_KEPT) windows.delete(far.shift());
          return windows.get(w);
        }).finally(() => asked.delete(w)));
      }
      return asked.get(w);
    }
    function failed(e) { rv.error = String(e); say('view-message', String(e)); }
    function replayPairHistory(a, b) {  // the pair's level over the last steps the page holds
      const [i, j] = a < b ? [a, b] : [b, a];
      const key = i * world.n + j, cur = rv.frame, steps = [], loss = [];
      for (let w = Math.floor(Math.max(0, cur - HISTORY) / W); w <= Math.floor(cur / W); w++) {
        const win = windows.get(w);
        if (!win) continue;  // a window not held: a gap in the chart
        const from = Math.max(win.start, cur - HISTORY) - win.start;
        const to = Math.min(win.start + win.frames.length - 1, cur) - win.start;
        const kf = Math.floor(from / KEYFRAME) * KEYFRAME;
        let q = win.keyframes[kf / KEYFRAME].links.get(key);
        for (let x = kf; x <= to; x++) {
          if (x > kf) q = levelAfter(win.frames[x], key, q);
          if (x >= from) { steps.push(win.start + x - 1); loss.push(q === undefined ? 1 : q / world.levels); }
        }
      }
      return {steps, loss};
    }
    function levelAfter(f, key, q) {
      for (const level in f.la || {}) if (f.la[level].includes(key)) return Number(level);
      if ((f.lr || []).includes(key)) return undefined;
      return q;
    }
    function showFrame(win, p) {
      const x = p - win.start, k = Math.floor(x / KEYFRAME);
      world.restore(win.keyframes[k]);
      for (let q = k * KEYFRAME + 1; q <= x; q++) world.apply(win.frames[q]);
      world.trails = win.trail.map((first, i) => {  // the first frame's trail, then the positions
        const tr = first.slice();
        for (let q = 1; q <= x; q++) {
          const pos = win.positions[q];
          if (!Number.isNaN(pos[2 * i])) tr.push(pos[2 * i], pos[2 * i + 1]);
        }
        return tr.slice(Math.max(0, tr.length - 2 * TRAIL));
      });
      $('slider').value = String(p);
      rv.frame = p;
      status(); pairPanel(); schedule();
    }
    function seek(p) {  // shown now if its window is here, else once it came (if still wanted)
      p = Math.max(0, Math.min(total - 1, p));
      wanted = p;
      const w = Math.floor(p / W), win = windows.get(w);
      if (!win) { load(w).then(() => { if (wanted === p) seek(p); }).catch(failed); return; }
      showFrame(win, p);
      if (p - win.start >= W / 2 && (w + 1) * W < total) load(w + 1).catch(() => {});  // ahead
    }
    rv.seek = seek;

    if (scene.mode === 'replay') {
      try { await load(0); } catch (e) { failed(e); return; }
      rv.frames = total;
      const slider = $('slider');
      slider.max = String(total - 1);
      slider.addEventListener('input', () => seek(Number(slider.value)));
      let timer = null;
      const play = () => {
        if (timer) { clearInterval(timer); timer = null; say('play', 'Play'); return; }
        if (Number(slider.value) >= total - 1) seek(0);
        say('play', 'Pause');
        timer = setInterval(() => {
          const next = Number(slider.value) + 1;
          if (next >= total) { play(); return; }
          seek(next);
        }, 1000 * scene.step_s / Number($('speed').value));
      };
      $('play').addEventListener('click', play);
      $('speed').addEventListener('change', () => { if (timer) { play(); play(); } });
      seek(0);
      rv.ready = true;
      return;
    }

    // -- live: the stream, with the cookie (same origin)
    const control = (what) => request('POST', `${expBase}/${what}`)
      .then((s) => { world.info.state = s.state; world.info.paused = s.state === 'paused'; status(); })
      .catch((e) => say('view-message', String(e)));
    $('pause').addEventListener('click', () => control('pause'));
    $('resume').addEventListener('click', () => control('resume'));
    $('stop').addEventListener('click', () => control('stop'));
    const stream = new EventSource(`${base}/stream`);
    stream.onmessage = (ev) => {
      const f = JSON.parse(ev.data);
      rv.bytes += ev.data.length;
      if (f.f !== 'info' && f.f !== 'end') { rv.frames += 1; rv.lastFrameBytes = ev.data.length; }
      const drawn = world.apply(f);
      if (f.f === 'end') stream.close();
      status();
      if (drawn) { if (selected.length === 2) pairPanel(); schedule(); }
      rv.ready = true;
    };
    stream.onerror = () => {
      if (stream.readyState === EventSource.CLOSED) {
        request('GET', `${base}/scene`).catch(() => {});  // says "signed out" on a 401
      }
    };
    schedule();
  }

  const page = document.body.dataset.page;
  if (page === 'list') listPage();
  else if (page === 'view') viewPage();
  else if (page === 'signin') { const t = $('token'); if (t) t.focus(); }
})();
