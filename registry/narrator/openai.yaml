description: a VLM behind any OpenAI-compatible chat-completions server (vLLM, Ollama, llama.cpp, LM Studio)
params:
  base_url: the server's OpenAI-compatible API root (e.g. http://127.0.0.1:8000/v1)
  model: the model name the server serves (the paper used Qwen2-VL-72B-Instruct)
  api_key_env: the environment variable holding the API key (never a value on the command line or in a file)
  prompt: 'the prompt file: a name under registry/narrator/ or a path'
  timeout: seconds per request
  retries: retries after a timeout, 429, 5xx or a reply that is not a chat completion
  backoff: first retry delay in seconds (doubled each retry, jittered)
  max_backoff: longest retry delay in seconds
  max_tokens: the answer's token budget
  temperature: sampling temperature
  image_width: the overlay image is resized to this width before it is sent
