"""Narration of a dataset's frames: the `narrator` plugin kind and the template narrator
(`plugins`), any OpenAI-compatible VLM (`vlm`), the frame a narrator sees (`overlay`), narrating
a whole GNM folder, resumably (`folder`), and `n2n data narrate` / `n2n data show` (`commands`).

Kept import-free on purpose: `import n2n.narration` must not pull numpy, torch or PIL.
"""
