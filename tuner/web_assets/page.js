// The tuner's few page-side behaviours viser has no Python API for (loaded once by tuner/ui/strip.py).
//
// * Keyboard: Esc is STOP (also while typing), Space plays/pauses, the left/right arrows step the
//   replay — each clicks the panel's own button, so the server sees exactly what a mouse click sends.
// * Number boxes: text that is not a plain decimal number ("abc", "1e3") is refused in the box itself
//   before the slider sees it, with the allowed range in the box's unit next to the box, and the box
//   gets the slider's value back (box = slider always). Range checks happen on the server as well.
// * The status strip's STOP button (outside the scrolling panel) clicks the panel's STOP button.
(function () {
  if (window.__tuner) return;
  const tuner = (window.__tuner = {});

  const buttons = () => [...document.querySelectorAll("button")];
  const byText = (test) => buttons().find((b) => test(b.textContent.trim()) && !b.disabled);
  tuner.stop = function () {
    const real = buttons().find((b) => b.textContent.trim().startsWith("STOP ROBOT") && !b.closest("#tuner-strip"));
    if (real) real.click();
    return !!real;
  };

  const typing = (el) =>
    el && (el.tagName === "TEXTAREA" || (el.tagName === "INPUT" && el.type !== "checkbox") || el.isContentEditable);

  window.addEventListener(
    "keydown",
    (e) => {
      if (e.key === "Escape") {
        if (tuner.stop()) e.preventDefault();
        return;
      }
      const el = document.activeElement;
      if (typing(el) || e.ctrlKey || e.metaKey || e.altKey) return;
      if (e.key === " " && !(el && el.tagName === "BUTTON")) {
        const b = byText((t) => t === "Play" || t === "Pause");
        if (b) { b.click(); e.preventDefault(); }
      } else if ((e.key === "ArrowLeft" || e.key === "ArrowRight") && !(el && el.getAttribute("role") === "slider")) {
        const b = byText((t) => t === (e.key === "ArrowLeft" ? "◀ step" : "step ▶"));
        if (b) { b.click(); e.preventDefault(); }
      }
    },
    true,
  );

  // -- number boxes ------------------------------------------------------------------------------
  const PLAIN = /^-?\d*[.,]?\d*$/;
  const sliderOf = (box) => {
    const row = box.closest(".mantine-Flex-root") || box.parentElement;
    return row ? row.querySelector("[role=slider]") : null;
  };
  const unitOf = (box) => {
    let n = box;
    for (let i = 0; i < 8 && n; i++, n = n.parentElement) {
      const label = n.querySelector && n.querySelector("label");
      if (label) { const m = label.textContent.match(/\[([^\]]+)\]\s*$/); return m ? " " + m[1] : ""; }
    }
    return "";
  };
  let note = null;
  tuner.note = function (box, text) {
    if (!note) {
      note = document.createElement("div");
      note.id = "tuner-box-note";
      note.setAttribute("role", "alert");
      note.style.cssText =
        "position:fixed;z-index:1000;background:#fff4f4;color:#b00020;border:1px solid #b00020;" +
        "border-radius:4px;padding:2px 6px;font:12px sans-serif;max-width:260px;pointer-events:none";
      document.body.appendChild(note);
    }
    const r = box.getBoundingClientRect();
    note.textContent = text;
    note.style.top = r.bottom + 2 + "px";
    note.style.right = window.innerWidth - r.right + "px";
    note.style.display = "block";
    clearTimeout(tuner.noteTimer);
    tuner.noteTimer = setTimeout(() => (note.style.display = "none"), 6000);
  };
  const setNative = (box, value) => {
    Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, "value").set.call(box, value);
  };
  window.addEventListener(
    "input",
    (e) => {
      const box = e.target;
      if (!box.classList || !box.classList.contains("mantine-NumberInput-input")) return;
      const text = box.value.trim();
      if (PLAIN.test(text)) return;
      e.stopImmediatePropagation();
      const slider = sliderOf(box);
      const now = slider ? slider.getAttribute("aria-valuenow") : "";
      setNative(box, now);
      if (slider) {
        const lo = slider.getAttribute("aria-valuemin"), hi = slider.getAttribute("aria-valuemax");
        tuner.note(box, `"${text}" is not a number: type a value within [${lo}, ${hi}]${unitOf(box)}; nothing was evaluated.`);
      }
    },
    true,
  );
  // an emptied box gets the slider's value back when it loses focus
  window.addEventListener(
    "blur",
    (e) => {
      const box = e.target;
      if (!box.classList || !box.classList.contains("mantine-NumberInput-input")) return;
      const slider = sliderOf(box);
      if (slider && box.value.trim() === "") setNative(box, slider.getAttribute("aria-valuenow"));
    },
    true,
  );
})();
