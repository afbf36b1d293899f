"""The package's shape: no import cycle, and serving code that never reaches training code."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1] / "panojax"


def _module_name(path):
  parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph():
  """{module: panojax modules it imports, at module level or inside functions}."""
  modules = {_module_name(p): p for p in ROOT.rglob("*.py")}
  graph = {}
  for name, path in modules.items():
    deps = set()
    for node in ast.walk(ast.parse(path.read_text())):
      if isinstance(node, ast.Import):
        deps |= {a.name for a in node.names if a.name.startswith("panojax")}
      elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("panojax"):
        for a in node.names:  # `from panojax import io` names a module; `from x import f` not
          deps.add(
            f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
          )
    graph[name] = {d for d in deps if d in modules and d != name}
  return graph


def _reachable(graph, start):
  seen, todo = set(), [start]
  while todo:
    for dep in graph[todo.pop()]:
      if dep not in seen:
        seen.add(dep)
        todo.append(dep)
  return seen


def test_no_import_cycle():
  graph = import_graph()
  assert "panojax.training.step" in graph["panojax.training.loop"]  # the graph sees imports
  assert sorted(m for m in graph if m in _reachable(graph, m)) == []


def test_inference_reaches_no_training_code():
  reached = _reachable(import_graph(), "panojax.inference")
  assert "panojax.models.panodepth" in reached and "panojax.checkpoint" in reached
  assert not [m for m in reached if m.startswith("panojax.training")]
  assert not [m for m in reached if m in ("panojax.cpu_setup", "panojax.predict")]
