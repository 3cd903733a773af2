description: a VLM behind any OpenAI-compatible chat-completions server (vLLM, Ollama, llama.cpp, LM Studio)
params:
  base_url: http://127.0.0.1:8000/v1
  model: Qwen/Qwen2-VL-72B-Instruct
  api_key_env: OPENAI_API_KEY
  prompt: social_llava.prompt.txt
  timeout: 60.0
  retries: 4
  backoff: 1.0
  max_backoff: 30.0
  max_tokens: 120
  temperature: 0.2
  image_width: 480
