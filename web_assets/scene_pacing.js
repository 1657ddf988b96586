// Loaded first into viser's page by the console's proxy (server.web.viser_proxy): paces
// the 3D scene's frames so that a software-rendered scene cannot starve the page.
// A frame callback that draws WebGL is the scene's render loop (the panel's callbacks
// never draw). In "light" mode such a callback runs at most LIGHT_FPS times a second
// (viser applies the scene's messages in that loop, so they wait for it too); in "off"
// mode (traces only) the scene's box is hidden, which viser takes as out of view: its loop
// goes on applying messages and draws nothing. The console page picks the mode
// (window.rcmScenePacing.set); the choice is kept per browser (localStorage).
(function () {
  "use strict";
  const MODES = ["live", "light", "off"];
  const LIGHT_FPS = 2;
  const STORAGE_KEY = "rcm.scene3d";
  const SOFTWARE_RENDERERS = /swiftshader|llvmpipe|softpipe|software/i;
  const nativeFrame = window.requestAnimationFrame.bind(window);
  const nativeCancel = window.cancelAnimationFrame.bind(window);
  const drawingCallbacks = new WeakSet();
  let drew = false;
  let lastDrawingFrameMs = -Infinity;
  let drawingFrames = 0; // frames that drew, since the page loaded
  let sceneCanvas = null; // the canvas the scene draws on
  let held = []; // [id, callback] of drawing callbacks waiting for their turn
  let nextId = -1; // held callbacks get negative ids, so cancel can find them

  function softwareRenderer() {
    try {
      const gl = document.createElement("canvas").getContext("webgl");
      if (!gl) return true;
      const info = gl.getExtension("WEBGL_debug_renderer_info");
      const name = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : "";
      const lose = gl.getExtension("WEBGL_lose_context");
      if (lose) lose.loseContext();
      return SOFTWARE_RENDERERS.test(String(name));
    } catch (err) {
      return false;
    }
  }

  const software = softwareRenderer();
  function storedMode() {
    try {
      const stored = window.localStorage.getItem(STORAGE_KEY);
      return MODES.includes(stored) ? stored : null;
    } catch (err) {
      return null;
    }
  }
  let mode = storedMode() || (software ? "light" : "live");

  for (const proto of [window.WebGLRenderingContext, window.WebGL2RenderingContext]) {
    if (!proto) continue;
    for (const name of ["drawArrays", "drawElements", "drawArraysInstanced",
      "drawElementsInstanced"]) {
      const draw = proto.prototype[name];
      if (!draw) continue;
      proto.prototype[name] = function (...args) {
        drew = true;
        if (sceneCanvas !== this.canvas) {
          sceneCanvas = this.canvas;
          showCanvas();
        }
        return draw.apply(this, args);
      };
    }
  }

  function run(callback, timeMs) {
    drew = false;
    try {
      callback(timeMs);
    } finally {
      if (drew) {
        drawingCallbacks.add(callback);
        lastDrawingFrameMs = timeMs;
        drawingFrames += 1;
      }
    }
  }

  function due(timeMs) {
    return mode !== "light" || timeMs - lastDrawingFrameMs >= 1000 / LIGHT_FPS - 2;
  }

  // Held drawing callbacks are offered every native frame and run once due.
  function offerHeld(timeMs) {
    if (!held.length) return;
    if (!due(timeMs)) {
      nativeFrame(offerHeld);
      return;
    }
    const ready = held;
    held = [];
    for (const [, callback] of ready) run(callback, timeMs);
  }

  window.requestAnimationFrame = function (callback) {
    if (!drawingCallbacks.has(callback)) return nativeFrame((t) => run(callback, t));
    const id = nextId--;
    held.push([id, callback]);
    if (held.length === 1) nativeFrame(offerHeld);
    return id;
  };
  window.cancelAnimationFrame = function (id) {
    if (id < 0) held = held.filter(([heldId]) => heldId !== id);
    else nativeCancel(id);
  };

  // viser watches the canvas's third ancestor (its viewer's box, in react-three-fiber's
  // two wrappers) for being in view; hidden, it draws nothing.
  function showCanvas() {
    document.documentElement.classList.toggle("rcm-scene-off", mode === "off");
    const box = sceneCanvas && sceneCanvas.parentElement &&
      sceneCanvas.parentElement.parentElement && sceneCanvas.parentElement.parentElement.parentElement;
    if (box) box.style.display = mode === "off" ? "none" : "";
  }

  function set(next) {
    if (!MODES.includes(next)) throw new Error(`3D view mode must be one of ${MODES}`);
    mode = next;
    try {
      window.localStorage.setItem(STORAGE_KEY, mode);
    } catch (err) { /* private mode: the choice lasts this load only */ }
    showCanvas();
  }

  const style = document.createElement("style");
  style.textContent = "html.rcm-scene-off body::after { content: '3D view off (traces only): the panel " +
    "still works'; position: fixed; left: 16px; top: 16px; z-index: 1; padding: 4px 8px; " +
    "font: 13px system-ui, sans-serif; color: #495057; background: #f1f3f5; " +
    "border-radius: 4px; pointer-events: none; }";
  document.documentElement.appendChild(style);
  showCanvas();

  window.rcmScenePacing = {
    modes: MODES, lightFps: LIGHT_FPS, software,
    get mode() { return mode; },
    get frames() { return drawingFrames; },
    set,
  };
})();
